"""Calibration from /netftapi2.xml: good documents, malformed ones, missing fields, unit conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.ft.netft import (
    FORCE_UNIT_CODES,
    TORQUE_UNIT_CODES,
    Calibration,
    CalibrationError,
    force_unit_code,
    force_unit_scale,
    parse_calibration_xml,
    torque_unit_code,
    torque_unit_scale,
)
from drivers.sim.netft_server import calibration_xml

GOOD = """<?xml version="1.0" encoding="utf-8"?>
<netft>
<setserial>FT12345</setserial>
<cfgcpf> 1000000 </cfgcpf>
<cfgcpt>1000</cfgcpt>
<scfgfu>N</scfgfu>
<scfgtu>N-mm</scfgtu>
<comrdtrate>7000</comrdtrate>
</netft>
"""


def test_parses_the_four_fields_and_converts_to_si() -> None:
    cal = parse_calibration_xml(GOOD)
    assert cal == Calibration(1_000_000.0, 1000.0, "N", "N-mm")
    # 2.5 N and 0.75 N*m = 750 N*mm -> counts: 2.5e6 and 750 * 1000.
    counts = np.array([2_500_000, 0, -1_000_000, 750_000, 0, -1000])
    np.testing.assert_allclose(cal.to_si(counts), [2.5, 0.0, -1.0, 0.75, 0.0, -0.001])
    np.testing.assert_allclose(cal.to_counts(cal.to_si(counts)), counts)


def test_bytes_and_namespaces_and_nesting_are_accepted() -> None:
    doc = (
        b'<?xml version="1.0"?><ns:netft xmlns:ns="urn:x"><cfg><ns:cfgcpf>2</ns:cfgcpf>'
        b"<ns:cfgcpt>3.5</ns:cfgcpt></cfg><ns:scfgfu>lbf</ns:scfgfu><ns:scfgtu>lbf-in</ns:scfgtu></ns:netft>"
    )
    cal = parse_calibration_xml(doc)
    assert (cal.counts_per_force, cal.counts_per_torque, cal.force_units, cal.torque_units) == (
        2.0,
        3.5,
        "lbf",
        "lbf-in",
    )
    np.testing.assert_allclose(cal.counts_to_si[:3], 4.4482216152605 / 2)
    np.testing.assert_allclose(cal.counts_to_si[3:], 4.4482216152605 * 0.0254 / 3.5)


@pytest.mark.parametrize(
    "tag, meaning",
    [
        ("cfgcpf", "counts per force"),
        ("cfgcpt", "counts per torque"),
        ("scfgfu", "force unit"),
        ("scfgtu", "torque unit"),
    ],
)
def test_missing_field_is_named(tag: str, meaning: str) -> None:
    doc = "\n".join(line for line in GOOD.splitlines() if f"<{tag}>" not in line)
    with pytest.raises(CalibrationError, match=rf"no <{tag}> \({meaning}"):
        parse_calibration_xml(doc)


@pytest.mark.parametrize(
    "tag, value, pattern",
    [
        ("cfgcpf", "abc", r"<cfgcpf> \(counts per force unit\) must be a number, got 'abc'"),
        ("cfgcpf", "", r"<cfgcpf> .* must be a number, got ''"),
        ("cfgcpt", "0", r"<cfgcpt> .* must be a positive finite number, got '0'"),
        ("cfgcpt", "-5", r"<cfgcpt> .* positive finite"),
        ("cfgcpf", "inf", r"<cfgcpf> .* positive finite"),
        ("cfgcpf", "nan", r"<cfgcpf> .* positive finite"),
        ("scfgfu", "furlong", r"<scfgfu> \(force unit\): unknown force unit 'furlong'"),
        ("scfgtu", "N", r"<scfgtu> \(torque unit\): unknown torque unit 'N'"),
        ("scfgtu", "", r"<scfgtu> \(torque unit\) is empty"),
    ],
)
def test_bad_field_values_are_named(tag: str, value: str, pattern: str) -> None:
    lines = [f"<{tag}>{value}</{tag}>" if line.startswith(f"<{tag}>") else line for line in GOOD.splitlines()]
    with pytest.raises(CalibrationError, match=pattern):
        parse_calibration_xml("\n".join(lines))


@pytest.mark.parametrize("doc", [GOOD[: len(GOOD) // 2], "not xml at all", "", "<netft><cfgcpf>1</netft>"])
def test_malformed_xml_raises_calibration_error(doc: str) -> None:
    with pytest.raises(CalibrationError, match="not well-formed XML"):
        parse_calibration_xml(doc)


def test_calibration_error_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        parse_calibration_xml("<netft/>")


@pytest.mark.parametrize(
    "unit, newtons",
    [
        ("N", 1.0),
        ("kN", 1000.0),
        ("lbf", 4.4482216152605),
        ("klbf", 4448.2216152605),
        ("kgf", 9.80665),
        ("gf", 0.00980665),
        (" n ", 1.0),
    ],
)
def test_force_units(unit: str, newtons: float) -> None:
    assert math.isclose(force_unit_scale(unit), newtons, rel_tol=1e-12)


@pytest.mark.parametrize(
    "unit, newton_metres",
    [
        ("N-m", 1.0),
        ("Nm", 1.0),
        ("N·m", 1.0),
        ("N-mm", 1e-3),
        ("Nmm", 1e-3),
        ("kN-m", 1000.0),
        ("lbf-in", 0.1129848290276167),
        ("in-lbf", 0.1129848290276167),
        ("lbf-ft", 1.3558179483314004),
        ("ft-lbf", 1.3558179483314004),
        ("kgf-cm", 0.0980665),
        ("kgf-m", 9.80665),
        ("N-cm", 0.01),
    ],
)
def test_torque_units(unit: str, newton_metres: float) -> None:
    assert math.isclose(torque_unit_scale(unit), newton_metres, rel_tol=1e-12)


def test_invalid_calibration_values_are_refused() -> None:
    with pytest.raises(CalibrationError, match="counts_per_force must be > 0"):
        Calibration(0, 1)
    with pytest.raises(CalibrationError, match="counts_per_torque must be a finite number"):
        Calibration(1, float("nan"))
    with pytest.raises(CalibrationError, match="unknown force unit"):
        Calibration(1, 1, "stone", "N-m")
    with pytest.raises(CalibrationError, match="counts_per_force must be a finite number"):
        Calibration(True, 1)  # type: ignore[arg-type]


def test_si_constructor() -> None:
    cal = Calibration.si(100, 1000)
    np.testing.assert_allclose(cal.counts_to_si, [0.01] * 3 + [0.001] * 3)


# --- the unit codes (cfgfu / cfgtu) beside the unit names (scfgfu / scfgtu) ------------------------------
def test_unit_codes_are_atis_numbering() -> None:
    assert FORCE_UNIT_CODES == {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kgf", 6: "gf"}
    assert TORQUE_UNIT_CODES == {1: "lbf-in", 2: "lbf-ft", 3: "N-m", 4: "N-mm", 5: "kgf-cm", 6: "kN-m"}
    assert force_unit_code("N") == 2 and force_unit_code("lb") == 1
    assert torque_unit_code("Nm") == torque_unit_code("N-m") == 3 and torque_unit_code("in-lbf") == 1
    assert torque_unit_code("N-cm") is None  # a unit rig converts but the box cannot report


def test_codes_agreeing_with_the_names_are_accepted() -> None:
    doc = GOOD.replace("<scfgfu>", "<cfgfu>2</cfgfu><scfgfu>").replace("<scfgtu>", "<cfgtu>4</cfgtu><scfgtu>")
    assert parse_calibration_xml(doc) == Calibration(1_000_000.0, 1000.0, "N", "N-mm")


def test_a_code_alone_gives_the_unit() -> None:
    lines = [line for line in GOOD.splitlines() if "scfg" not in line]
    doc = "\n".join(lines).replace("</netft>", "<cfgfu>1</cfgfu><cfgtu>2</cfgtu></netft>")
    cal = parse_calibration_xml(doc)
    assert (cal.force_units, cal.torque_units) == ("lbf", "lbf-ft")


@pytest.mark.parametrize(
    "extra, pattern",
    [
        ("<cfgfu>1</cfgfu>", r"<cfgfu> 1 means lbf, but <scfgfu> says 'N'"),
        ("<cfgtu>3</cfgtu>", r"<cfgtu> 3 means N-m, but <scfgtu> says 'N-mm'"),
        ("<cfgfu>9</cfgfu>", r"<cfgfu> \(force unit code\) must be one of 1 = lbf, .*6 = gf, got '9'"),
        ("<cfgtu>Nm</cfgtu>", r"<cfgtu> \(torque unit code\) must be one of .* got 'Nm'"),
    ],
)
def test_codes_that_disagree_with_the_names_are_refused(extra: str, pattern: str) -> None:
    with pytest.raises(CalibrationError, match=pattern):
        parse_calibration_xml(GOOD.replace("</netft>", f"{extra}</netft>"))


def test_neither_name_nor_code_is_named() -> None:
    doc = "\n".join(line for line in GOOD.splitlines() if "scfgtu" not in line)
    with pytest.raises(CalibrationError, match=r"no <scfgtu> \(torque unit\) and no <cfgtu>"):
        parse_calibration_xml(doc)


@pytest.mark.parametrize("force, torque", [("N", "Nm"), ("lbf", "lbf-in"), ("kgf", "kgf-cm"), ("kN", "kN-m")])
def test_the_sim_box_serves_codes_and_names_that_agree(force: str, torque: str) -> None:
    cal = Calibration(1_000_000.0, 1000.0, force, torque)
    doc = calibration_xml(cal)
    for tag in (
        "prodname",
        "setcfgsel",
        "cfgcalsel",
        "cfgcpf",
        "cfgcpt",
        "cfgfu",
        "cfgtu",
        "scfgfu",
        "scfgtu",
    ):
        assert f"<{tag}>" in doc, tag
    assert (
        f"<cfgfu>{force_unit_code(force)}</cfgfu>" in doc
        and f"<cfgtu>{torque_unit_code(torque)}</cfgtu>" in doc
    )
    assert parse_calibration_xml(doc) == cal  # names and codes checked against each other


def test_the_sim_box_refuses_a_unit_the_real_box_cannot_report() -> None:
    with pytest.raises(ValueError, match=r"a Net F/T reports torque in lbf-in, .*not 'N-cm'"):
        calibration_xml(Calibration(1.0, 1.0, "N", "N-cm"))
