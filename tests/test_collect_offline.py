"""The parts of `rig collect` that need no devices: which nominal scan a contact session is normalized by."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from rig.collect import find_nominal, load_normalization
from rig.recorder import TOPIC_NOMINAL, EpisodeWriter, write_session_yaml
from tests.support import box_cloud, cloud_message, minimal_raw_config


def nominal_session(
    root: Path, name: str, created: str, *, status: str | None = "complete", scale=7.5
) -> Path:
    """A nominal_scan session ``name`` made at ``created``; its episode closed as ``status`` (None: the
    process died, no footer)."""
    d = root / name
    d.mkdir(parents=True)
    write_session_yaml(
        d,
        rig_config=minimal_raw_config(),
        protocol="nominal_scan",
        parameters={},
        seed=0,
        object_id="spatula_1",
    )
    doc = yaml.safe_load((d / "session.yaml").read_text())
    doc["created"] = created
    (d / "session.yaml").write_text(yaml.safe_dump(doc))
    path = d / "episode_0000.mcap"
    w = EpisodeWriter(path, {"protocol": "nominal_scan"}, chunk_size=1024)
    w.write(TOPIC_NOMINAL, cloud_message(*box_cloud(np.random.default_rng(0), 500)))
    w.write_metadata("normalization", {"scale": repr(scale), "offset": "0.0,0.0,0.12"})
    w.close(status=status or "complete", reason="safety: stopped" if status == "aborted" else "")
    if status is None:
        whole = path.read_bytes()
        path.write_bytes(whole[: len(whole) // 2])
    return path


def test_find_nominal_takes_the_newest_complete_scan(tmp_path: Path) -> None:
    older = nominal_session(tmp_path, "a_nominal_scan_spatula_1", "2026-01-01T10:00:00.000Z", scale=7.0)
    assert find_nominal(tmp_path, "spatula_1") == older
    nominal_session(tmp_path, "b_nominal_scan_spatula_1", "2026-01-02T10:00:00.000Z", status="aborted")
    nominal_session(tmp_path, "c_nominal_scan_spatula_1", "2026-01-03T10:00:00.000Z", status=None)
    assert find_nominal(tmp_path, "spatula_1") == older, "an aborted or unfinished scan is never picked"
    assert load_normalization(older).scale == 7.0
    newest = nominal_session(tmp_path, "d_nominal_scan_spatula_1", "2026-01-04T10:00:00.000Z", scale=8.0)
    assert find_nominal(tmp_path, "spatula_1") == newest
    assert (
        find_nominal(tmp_path, "spatula_2") is None and find_nominal(tmp_path / "nope", "spatula_1") is None
    )


def test_a_resumed_session_keeps_the_nominal_scan_it_named(tmp_path: Path) -> None:
    from rig.collect import _resumed_nominal, nominal_reference
    from rig.errors import RecordingError
    from rig.recording import nominal_sha256

    named = nominal_session(tmp_path, "a_nominal_scan_spatula_1", "2026-01-01T10:00:00.000Z", scale=7.0)
    nominal_session(tmp_path, "b_nominal_scan_spatula_1", "2026-01-02T10:00:00.000Z", scale=8.0)
    ref = nominal_reference(named, tmp_path)
    assert ref == {"sha256": nominal_sha256(named), "episode": "a_nominal_scan_spatula_1/episode_0000.mcap"}
    session = tmp_path / "c_spatula_table_spatula_1"
    session.mkdir()
    write_session_yaml(
        session,
        rig_config=minimal_raw_config(),
        protocol="spatula_table",
        parameters={},
        seed=0,
        object_id="spatula_1",
        extra={"nominal": ref},
    )
    assert _resumed_nominal(session, "spatula_1") == named, "not the newest scan: the one the session named"
    (tmp_path / "a_nominal_scan_spatula_1").rename(tmp_path.parent / "moved_away")
    with pytest.raises(RecordingError, match=r"normalized by the nominal scan a_nominal_scan_spatula_1.*put"):
        _resumed_nominal(session, "spatula_1")
    legacy = tmp_path / "d_spatula_table_spatula_1"
    legacy.mkdir()
    write_session_yaml(
        legacy,
        rig_config=minimal_raw_config(),
        protocol="spatula_table",
        parameters={},
        seed=0,
        object_id="x",
    )
    assert _resumed_nominal(legacy, "spatula_1") is None, "an older session: collect looks the scan up"
