"""`companion demo`, the README's main job, end to end in its own process: the built-in
simulator, the live companion pushing and verifying, the heading scored against the truth.
It once waited for a predicted error (0.03°) the honest prediction never reaches, timed out
at READY and exited 1 with nothing pushed; no test ran it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_demo_pushes_verifies_and_holds_its_prediction(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "companion", "demo", "--out", str(tmp_path),
                           "--timeout", "400"],  # wall s at most: generous on a loaded machine
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    out = proc.stdout
    assert proc.returncode == 0, out[-3000:] + proc.stderr[-3000:]
    assert "final state: VERIFIED" in out, out[-3000:]
    predicted = {int(i): float(x) for i, x in re.findall(
        r"push writes compass (\d): ([\d.]+)° predicted on the vehicle", out)}
    scored = {int(i): (float(b), float(a)) for i, b, a in re.findall(
        r"compass (\d): heading error rms: before ([\d.]+) deg, after ([\d.]+) deg", out)}
    assert set(predicted) == set(scored) == {1, 2}, out[-3000:]
    for index, (before_deg, after_deg) in scored.items():
        assert before_deg > 10.0, (index, before_deg)  # the ship's iron, uncorrected
        # the vehicle's heading after the push within twice what was predicted for it
        assert after_deg <= 2.0 * predicted[index], (index, after_deg, predicted[index])
    assert (tmp_path / "state" / "calibration" / "calibration.json").exists()
