"""bench/substeps.py --quick: the reference replays itself exactly, the default keeps stacks still, 20 ms x 2 not."""
import json
import runpy
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "substeps.py"
REST_BOUND_MM = 1.0  # the stacks-at-rest bar of docs/design.md, "Physics setting"


def test_quick_table(tmp_path, monkeypatch):
    out = tmp_path / "substeps.json"
    monkeypatch.setattr(sys, "argv", ["substeps.py", "--quick", "--out", str(out)])
    bench = runpy.run_path(str(BENCH), run_name="__main__")
    res = json.loads(out.read_text())
    rows = {r["setting"]: r for r in res["results"]}
    meta = res["meta"]
    assert meta["cpu_count"] >= 1 and meta["platform"] and meta["reference"] in rows
    ref = rows[meta["reference"]]
    # The open-loop actions were recorded on the reference: replaying them there is the same trajectory.
    assert ref["obj_err_max_mm"] == 0.0 and ref["grip_err_max_mm"] == 0.0 and ref["closed_obj_err_max_mm"] == 0.0
    default = rows[bench["default_setting"]()]
    assert default["rest_mm_max"] < REST_BOUND_MM and default["toppled"] == 0 and default["blowups"] == 0
    # 20 ms softens the 10 ms contacts to 40 ms (MuJoCo's 2 x timestep floor): the stacks sink visibly.
    assert rows["20x2"]["rest_mm_max"] > REST_BOUND_MM
