"""Wire-level tests: the UDP client against the simulated Net F/T over loopback (RDT + HTTP)."""

from __future__ import annotations

import http.server
import logging
import math
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.ft.netft import (
    CalibrationError,
    FTStatusError,
    FTTimeoutError,
    GapKind,
    NetFTConnectionError,
    NetFTStateError,
    RdtCommand,
    pack_request,
)
from drivers.ft.netft_udp import FTSample, NetFTUdpClient, fetch_calibration
from drivers.sim.netft_server import NetFTFaults, SimFTSensor, SimNetFTServer

RATE = 2000.0
CONSTANT = np.array([1.5, -2.0, 9.0, 0.12, -0.05, 0.02])


def moving_wrench(t_ns: int) -> np.ndarray:
    t = t_ns * 1e-9
    return np.array(
        [
            2.0 * math.sin(t),
            -1.0 + math.cos(0.7 * t),
            5.0 + 3.0 * math.sin(1.3 * t),
            0.1 * math.sin(t),
            0.05,
            -0.02 * math.cos(t),
        ]
    )


def quiet(**kw: object) -> dict[str, object]:
    """Server options with no offset/drift and small noise, overridable."""
    opts: dict[str, object] = {
        "rate_hz": RATE,
        "noise_std": (0.01, 0.0002),
        "offset_std": 0.0,
        "drift_per_s": 0.0,
    }
    opts.update(kw)
    return opts


@pytest.fixture
def server() -> Iterator[SimNetFTServer]:
    with SimNetFTServer(lambda t: CONSTANT, **quiet()) as srv:  # type: ignore[arg-type]
        yield srv


def client_for(srv: SimNetFTServer, **kw: object) -> NetFTUdpClient:
    return NetFTUdpClient("127.0.0.1", srv.rdt_port, srv.http_port, **kw)  # type: ignore[arg-type]


def read_n(client: NetFTUdpClient, n: int, timeout: float = 3.0) -> list[FTSample]:
    out: list[FTSample] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        out.extend(client.read_many(n - len(out), timeout=max(0.01, deadline - time.monotonic())).samples())
    return out


def test_reads_calibrated_wrenches_matching_the_source_in_non_si_units() -> None:
    noise = (0.01, 0.0002)
    with (
        SimNetFTServer(
            moving_wrench,
            **quiet(
                force_units="lbf",
                torque_units="lbf-in",
                noise_std=noise,  # type: ignore[arg-type]
                counts_per_force=100_000,
                counts_per_torque=2_000_000,
            ),
        ) as srv,
        client_for(srv) as client,
    ):
        assert client.calibration.force_units == "lbf" and client.calibration.torque_units == "lbf-in"
        client.start_streaming()
        samples = read_n(client, 400)
        errors = []
        for s in samples:
            # ft_sequence follows the box clock: sample time = epoch + ft_sequence / rate (within a period).
            t_ns = srv.sensor.epoch_ns + int(s.ft_sequence * 1e9 / RATE)
            errors.append(s.wrench - moving_wrench(t_ns))
            assert s.wrench.dtype == np.float64 and s.wrench.shape == (6,)
            assert s.status == 0 and s.status_ok and s.status_flags == ()
            assert s.host_time_ns > 0
        err = np.array(errors)
        std = np.array([noise[0]] * 3 + [noise[1]] * 3)
        assert np.all(np.abs(err) < 6 * std + 1e-4)
        np.testing.assert_array_less(np.abs(err.mean(axis=0)), 0.5 * std)
        np.testing.assert_allclose(err.std(axis=0), std, rtol=0.25)
        rdt = [s.rdt_sequence for s in samples]
        assert rdt == list(range(1, 401))
        assert [s.gap.kind for s in samples[1:]] == [GapKind.IN_ORDER] * 399
        assert samples[0].gap.kind == GapKind.FIRST
        stats = client.stats
        assert (stats.lost, stats.duplicates, stats.reordered, stats.delivered) == (0, 0, 0, 400)


def test_bias_command_zeroes_the_reading() -> None:
    noise = (0.02, 0.0005)
    with (
        SimNetFTServer(
            lambda t: CONSTANT,
            **quiet(noise_std=noise, offset_std=(2.0, 0.05), drift_per_s=(0.01, 0.0002)),  # type: ignore[arg-type]
        ) as srv,
        client_for(srv) as client,
    ):
        client.start_streaming()
        before = np.array([s.wrench for s in read_n(client, 200)]).mean(axis=0)
        # Before the bias the reading is truth + the sensor's zero offset (seeded, several N).
        np.testing.assert_allclose(before, CONSTANT + srv.sensor.offset, atol=0.02)
        assert np.abs(srv.sensor.offset[:3]).max() > 0.5
        client.bias()
        assert srv.wait_for_command(RdtCommand.SET_SOFTWARE_BIAS, timeout=2.0)
        first_biased = srv.bias_rdt_sequence
        assert first_biased is not None
        after: list[np.ndarray] = []
        deadline = time.monotonic() + 5.0
        while len(after) < 400 and time.monotonic() < deadline:
            after.extend(s.wrench for s in client.read_many(400).samples() if s.rdt_sequence >= first_biased)
        mean = np.array(after).mean(axis=0)
        std = np.array([noise[0]] * 3 + [noise[1]] * 3)
        # The bias subtracts one (noisy) reading: what remains is minus that sample's noise.
        np.testing.assert_array_less(np.abs(mean), 4.5 * std)


def test_drop_reorder_and_duplicate_faults_are_counted_exactly() -> None:
    faults = NetFTFaults(drop={10, 20, 30}, duplicate={40, 41}, reorder={50, 60})
    with SimNetFTServer(lambda t: CONSTANT, **quiet(), faults=faults) as srv, client_for(srv) as client:  # type: ignore[arg-type]
        client.start_streaming(sample_count=100)
        samples = read_n(client, 97)
        stats = client.stats
        assert (stats.lost, stats.duplicates, stats.reordered) == (3, 2, 2)
        assert stats.received == 99 and stats.delivered == 97  # two duplicates received, not delivered
        order = [s.rdt_sequence for s in samples]
        assert order.index(51) < order.index(50) and order.index(61) < order.index(60)
        by_seq = {s.rdt_sequence: s for s in samples}
        assert by_seq[11].gap == (GapKind.GAP, 1)
        assert by_seq[51].gap == (GapKind.GAP, 1)
        assert by_seq[50].gap.kind == GapKind.REORDERED
        assert set(by_seq) == set(range(1, 101)) - {10, 20, 30}
        with pytest.raises(FTTimeoutError):  # the finite stream is over: nothing more comes
            client.read(timeout=0.1)


def test_drop_every_kth_packet() -> None:
    with (
        SimNetFTServer(lambda t: CONSTANT, **quiet(), faults=NetFTFaults(drop_every=7)) as srv,
        client_for(srv) as client,
    ):  # type: ignore[arg-type]
        client.start_streaming(sample_count=71)
        samples = read_n(client, 61)
        assert client.stats.lost == 10
        assert sum(s.gap.lost_before for s in samples) == 10
        assert all(s.rdt_sequence % 7 for s in samples)


def test_duplicates_can_be_delivered_when_asked() -> None:
    faults = NetFTFaults(duplicate={5})
    with (
        SimNetFTServer(lambda t: CONSTANT, **quiet(), faults=faults) as srv,
        client_for(srv, drop_duplicates=False) as client,
    ):  # type: ignore[arg-type]
        client.start_streaming(sample_count=10)
        samples = read_n(client, 11)
        assert [s.rdt_sequence for s in samples].count(5) == 2
        assert [s.gap.kind for s in samples].count(GapKind.DUPLICATE) == 1


def test_non_zero_status_is_flagged_counted_and_logged(
    server: SimNetFTServer, caplog: pytest.LogCaptureFixture
) -> None:
    server.faults.status = 0x80020000
    with client_for(server) as client, caplog.at_level(logging.WARNING, logger="drivers.ft.netft_udp"):
        client.start_streaming()
        samples = read_n(client, 50)
        assert all(s.status == 0x80020000 and not s.status_ok for s in samples)
        assert samples[0].status_flags == ("SATURATION", "ERROR_SUMMARY")
        assert client.stats.status_errors == 50 and client.stats.last_status == 0x80020000
        warnings = [r for r in caplog.records if "saturation" in r.getMessage()]
        assert len(warnings) == 1  # logged when the word changes, not per sample


def test_non_zero_status_raises_when_configured(server: SimNetFTServer) -> None:
    with client_for(server, on_status="raise") as client:
        client.start_streaming()
        read_n(client, 5)  # status 0 so far
        server.faults.status = 0x80000000 | 0x4000
        deadline = time.monotonic() + 3.0
        with pytest.raises(FTStatusError, match="watchdog") as info:
            while time.monotonic() < deadline:
                client.read_many(100)
        assert info.value.status == 0x80004000
        assert info.value.info.flags == ("WATCHDOG", "ERROR_SUMMARY")
        assert len(info.value.samples) >= 1  # the samples of that call are attached, not lost


def test_silent_sensor_times_out_then_streaming_restarts_automatically(server: SimNetFTServer) -> None:
    with client_for(server, restart_after_s=0.2) as client:
        client.start_streaming()
        read_n(client, 20)
        server.go_silent(0.6)
        with pytest.raises(FTTimeoutError, match="no RDT data"):
            for _ in range(10_000):  # drain what was in flight, then time out
                client.read_many(1000, timeout=0.15)
        assert client.stats.timeouts == 1
        sample = client.read(timeout=5.0)
        assert sample.gap.kind == GapKind.FIRST and sample.rdt_sequence == 1  # a new stream
        stats = client.stats
        assert stats.restarts >= 1 and stats.streams >= 2
        assert server.streams_started >= 2
        assert len(read_n(client, 50)) == 50


def test_restart_can_be_disabled(server: SimNetFTServer) -> None:
    with client_for(server, restart_after_s=None) as client:
        client.start_streaming()
        read_n(client, 5)
        server.go_silent(0.2)
        with pytest.raises(FTTimeoutError):
            for _ in range(10_000):
                client.read_many(1000, timeout=0.5)
        with pytest.raises(FTTimeoutError):
            client.read(timeout=0.3)
        assert client.stats.restarts == 0


def test_malformed_calibration_xml_gives_a_clear_error(server: SimNetFTServer) -> None:
    server.faults.malformed_xml = True
    client = client_for(server)
    with pytest.raises(CalibrationError, match=r"netftapi2\.xml.*not well-formed XML"):
        client.connect()
    client.close()
    server.faults.malformed_xml = False
    server.faults.xml_body = "<netft><cfgcpf>1000000</cfgcpf><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu></netft>"
    with pytest.raises(CalibrationError, match=r"no <cfgcpt> \(counts per torque unit\)"):
        fetch_calibration("127.0.0.1", server.http_port)


def test_http_404_for_other_paths(server: SimNetFTServer) -> None:
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(f"http://127.0.0.1:{server.http_port}/index.html", timeout=2)
    assert info.value.code == 404
    with urllib.request.urlopen(f"http://127.0.0.1:{server.http_port}/netftapi2.xml", timeout=2) as response:
        assert response.status == 200 and b"<cfgcpf>1000000</cfgcpf>" in response.read()


def test_box_without_the_page_or_unreachable_gives_connection_errors() -> None:
    class NotFound(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_error(404)

        def log_message(self, *args: object) -> None:
            return

    httpd = http.server.HTTPServer(("127.0.0.1", 0), NotFound)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    port = httpd.server_address[1]
    try:
        with pytest.raises(NetFTConnectionError, match=r"netftapi2\.xml answered HTTP 404"):
            fetch_calibration("127.0.0.1", port, 1.0)
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join()
    with pytest.raises(NetFTConnectionError, match="cannot GET"):
        fetch_calibration("127.0.0.1", port, 1.0)  # nobody listens there any more


def test_buffered_mode_packs_records_per_datagram() -> None:
    with SimNetFTServer(lambda t: CONSTANT, **quiet(buffer_size=10)) as srv, client_for(srv) as client:  # type: ignore[arg-type]
        client.start_streaming(sample_count=200, buffered=True)
        samples = read_n(client, 200)
        assert [s.rdt_sequence for s in samples] == list(range(1, 201))
        assert srv.wait_for_records(200, timeout=2.0)  # counters are updated after the datagrams leave
        assert srv.packets_sent == 20 and client.stats.lost == 0
        # Records of one datagram share its receive time.
        assert len({s.host_time_ns for s in samples}) <= 20


def test_buffered_mode_sleeps_until_the_datagram_is_due() -> None:
    """Buffered streaming (command 3) must not spin while a datagram fills: the RDT thread's CPU per record
    in buffered mode is at most that of real-time mode, measured in the same run on the same server (a ratio
    of CPU times, so a slow or busy machine moves both alike). Before the fix (the loop woke for the first
    record of a datagram and spun until its last was due) the ratio was 1.8 here, niced on a busy 2-core
    machine, against 0.3 after it."""
    n, rate = 1000, 1000.0  # a rate that leaves real-time mode idle most of the time, even on a slow machine
    with (
        SimNetFTServer(lambda t: CONSTANT, **quiet(rate_hz=rate, buffer_size=40)) as srv,  # type: ignore[arg-type]
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock,
    ):
        if srv.rdt_cpu_s() is None:
            pytest.skip("no per-thread CPU clock on this platform")
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.2)

        def drain() -> None:  # read everything, as a client would
            while True:
                try:
                    sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return

        threading.Thread(target=drain, daemon=True).start()
        cpu_per_record = {}
        for command in (RdtCommand.START_REALTIME, RdtCommand.START_BUFFERED):
            before, cpu0 = srv.records_produced, srv.rdt_cpu_s()
            sock.sendto(pack_request(command, n), ("127.0.0.1", srv.rdt_port))
            assert srv.wait_for_records(before + n, timeout=60.0)
            cpu_per_record[command] = (srv.rdt_cpu_s() - cpu0) / n  # type: ignore[operator]
        ratio = cpu_per_record[RdtCommand.START_BUFFERED] / cpu_per_record[RdtCommand.START_REALTIME]
        print(
            f"RDT thread CPU per record: real-time {cpu_per_record[RdtCommand.START_REALTIME] * 1e6:.1f} us, "
            f"buffered {cpu_per_record[RdtCommand.START_BUFFERED] * 1e6:.1f} us (ratio {ratio:.2f}); "
            f"{srv.late_wakeups} late wake-ups"
        )
        assert ratio < 1.0, f"buffered mode costs {ratio:.2f}x the CPU per record of real-time mode"


def test_garbage_datagrams_are_counted_not_decoded(server: SimNetFTServer) -> None:
    with client_for(server) as client:
        client.start_streaming()
        read_n(client, 5)
        server.send_garbage(b"\x01" * 37)
        server.send_garbage(b"")
        deadline = time.monotonic() + 3.0
        while client.stats.malformed < 2 and time.monotonic() < deadline:
            client.read_many(100)
        assert client.stats.malformed == 2
        assert client.stats.lost == 0


def test_pacing_follows_the_schedule() -> None:
    with SimNetFTServer(lambda t: CONSTANT, **quiet()) as srv, client_for(srv) as client:  # type: ignore[arg-type]
        client.start_streaming()
        t0 = time.monotonic()
        assert srv.wait_for_records(int(RATE), timeout=5.0)
        elapsed = time.monotonic() - t0
        # Never ahead of the schedule (the server paces by the monotonic clock); how far behind depends on
        # the machine's load, so the upper bound only catches a hang. That it keeps the schedule on average
        # is checked without a clock: one ft_sequence tick per record, no gap.
        assert elapsed + 0.005 >= (RATE - 2) / RATE
        assert elapsed < 60.0
        samples = read_n(client, int(RATE) - 10)
        ft = np.array([s.ft_sequence for s in samples], dtype=np.int64)
        assert np.all(np.diff(ft) == 1)  # one internal tick per record at the configured rate


def test_lifecycle_errors(server: SimNetFTServer) -> None:
    client = client_for(server)
    with pytest.raises(NetFTStateError, match="connect"):
        client.start_streaming()
    with pytest.raises(NetFTStateError, match="calibration"):
        _ = client.calibration
    client.connect()
    client.connect()  # idempotent
    with pytest.raises(NetFTStateError, match="start_streaming"):
        client.read(timeout=0.1)
    client.close()
    client.close()  # idempotent
    with pytest.raises(NetFTStateError, match="closed"):
        client.read()
    with pytest.raises(NetFTStateError, match="closed"):
        client.connect()
    server.close()
    server.close()  # idempotent


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="rdt_port"):
        NetFTUdpClient("127.0.0.1", rdt_port=0)
    with pytest.raises(ValueError, match="on_status"):
        NetFTUdpClient("127.0.0.1", on_status="explode")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="restart_after_s"):
        NetFTUdpClient("127.0.0.1", restart_after_s=0)
    with pytest.raises(ValueError, match="rate_hz"):
        SimNetFTServer(lambda t: CONSTANT, rate_hz=0)


def test_same_seed_same_sensor_readings() -> None:
    from drivers.ft.netft import Calibration

    cal = Calibration.si(1e6, 1e6)
    a = SimFTSensor(moving_wrench, cal, seed=7, epoch_ns=0)
    b = SimFTSensor(moving_wrench, cal, seed=7, epoch_ns=0)
    c = SimFTSensor(moving_wrench, cal, seed=8, epoch_ns=0)
    ra = [a.counts(k * 500_000)[0] for k in range(100)]
    assert ra == [b.counts(k * 500_000)[0] for k in range(100)]
    assert ra != [c.counts(k * 500_000)[0] for k in range(100)]


def test_saturation_sets_status() -> None:
    limits = [5.0, 5.0, 5.0, 1.0, 1.0, 1.0]
    with SimNetFTServer(lambda t: CONSTANT, **quiet(saturation_si=limits)) as srv, client_for(srv) as client:  # type: ignore[arg-type]
        client.start_streaming(sample_count=10)
        samples = read_n(client, 10)
        assert all("SATURATION" in s.status_flags for s in samples)
        assert all(abs(s.wrench[2] - 5.0) < 0.05 for s in samples)  # Fz 9 N clipped at the 5 N range


def test_read_many_respects_max_n_and_keeps_the_rest_of_a_datagram() -> None:
    with SimNetFTServer(lambda t: CONSTANT, **quiet(buffer_size=10)) as srv, client_for(srv) as client:  # type: ignore[arg-type]
        client.start_streaming(sample_count=60, buffered=True)
        seqs: list[int] = []
        while len(seqs) < 60:
            batch = client.read_many(3)
            assert 1 <= len(batch) <= 3
            assert batch.wrench.shape == (len(batch), 6) and batch.status_ok
            seqs.extend(int(s) for s in batch.rdt_sequence)
        assert seqs == list(range(1, 61))


def test_linger_batches_several_samples_per_call(server: SimNetFTServer) -> None:
    with client_for(server) as client:
        client.start_streaming()
        client.read()
        sizes = [len(client.read_many(1000, linger_s=0.01)) for _ in range(5)]
        assert max(sizes) >= 5  # 10 ms at 2 kHz is about 20 samples
        assert client.stats.lost == 0
