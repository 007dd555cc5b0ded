"""The regression guard of the method itself: on a small flexible dataset recorded on the sim rig, a model
trained here must estimate the bending clearly better than the rigid nominal shape (at most 0.7x its
Chamfer distance), and its contact latent must matter: the w/o-c_t ablation trained the same way finds the
contact line worse. Fails when stage 2 or the filter stops helping.

What it does not check yet (issue 12 stays open on it): that w/o c_t also has the worse *Chamfer
distance* on this set. Measured here (AMD EPYC, 2 cores): estimation CD x1e3 VIRDO++ 1.091, w/o c_t 0.968,
rigid 2.180; contact line 9.3 vs 13.1 vs 15.2 mm. Two training trajectories of 8 steps are too few for the
contact latent to add to the wrench in the Chamfer distance.

Runs ``bench/fidelity.py --size small`` end to end (``rig collect``, ``rig train --with-ablation``, ``rig
eval``) into temporary folders: seeded collection, seeded training (stages end by their epoch or patience
budget before their time budget here), so it is not flaky; about 11 minutes on two cores, so it is marked
``fidelity`` and run by CI after ``make test`` (``make fidelity``).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.fidelity

REPO = Path(__file__).resolve().parents[1]


def test_small_fidelity_virdo_beats_rigid_and_the_contact_latent_matters(tmp_path: Path) -> None:
    out = tmp_path / "fidelity.json"
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "bench" / "fidelity.py"),
            "--size",
            "small",
            "--data-root",
            str(tmp_path / "data"),
            "--runs",
            str(tmp_path / "runs"),
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=3000,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert all(d >= 1.0 for d in doc["deflection_mm_at_10n"].values()), "the tools must bend"
    (seed,) = doc["seeds"]
    test = seed["summary"]["test"]
    virdo, wo, rigid = (test[m]["est"] for m in ("virdo", "wo_contact", "rigid"))
    assert all(math.isfinite(v) for v in (virdo, wo, rigid)), test
    assert test["virdo"]["steps"] > 0 and test["virdo"]["failed"] == 0, test
    # the filter's estimate beats the rigid nominal shape by a clear margin
    assert virdo <= 0.7 * rigid, f"VIRDO++ {virdo:.3f} vs rigid {rigid:.3f}\n{res.stdout[-3000:]}"
    # and the contact latent matters: without it, the same training finds the contact line worse
    line, line_wo = test["virdo"]["line_est"], test["wo_contact"]["line_est"]
    assert line < line_wo, (
        f"contact line: VIRDO++ {line:.2f} mm vs w/o c_t {line_wo:.2f} mm\n{res.stdout[-3000:]}"
    )
    held = seed["summary"]["held_out"]
    assert held["virdo"]["steps"] > 0 and math.isfinite(held["virdo"]["est"]), held
    assert "stage 2" in " ".join(seed["stages"]), "rig train says how each stage ended"
