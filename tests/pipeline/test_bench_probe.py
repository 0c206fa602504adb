"""benchmarks/pipeline_probe.py: the primitive floor of bench_pipeline.py still measures.

The probe wraps library calls and runner steps by name (monkeypatching); when the code under
it is renamed the wrap either fails (an AttributeError: the floor part of the benchmark was
broken that way for weeks) or, worse, wraps something no longer called and reports 0 s.
This runs the floor measurement on one demo scan, in a child process (the probe patches
modules for good), and checks that every primitive of the floor was seen.
"""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CHILD = """
import json, sys
from pathlib import Path
sys.path.insert(0, str(Path(sys.argv[1]) / "benchmarks"))
import pipeline_probe as pp
res = pp.floor_measure(Path(sys.argv[2]), Path(sys.argv[1]) / "pipelines" / "demo.toml", Path(sys.argv[3]), 1)
Path(sys.argv[4]).write_text(json.dumps({"floor": list(pp.FLOOR), "res": res}))
"""


def test_floor_measure_sees_every_floor_primitive(demo2, tmp_path):
    out = tmp_path / "floor.json"
    args = [str(REPO), str(demo2 / "manifest.csv"), str(tmp_path / "cache"), str(out)]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(out.read_text())
    res = got["res"]
    assert res["failed"] == []
    calls = {}
    for r in res["records"]:
        calls[r["name"]] = calls.get(r["name"], 0) + r["calls"]
    missing = [name for name in got["floor"] if calls.get(name, 0) == 0]
    assert not missing, f"floor primitives never called under the probe: {missing}"
    # the runner steps the tables split the time into are seen too
    for part in ("execute_task (whole task)", "cache write (save + meta + fsync + rename)", "npz write"):
        assert calls.get(part, 0) > 0, part
    assert res["n_scans"] == 1 and len(res["scan_ids"]) == 1
