"""bench/tune_depth_count.py: the grid, the choice rule, scoring on hand-built depth images, bad flags, and a
smoke run whose JSON must agree with its CSV."""
import csv
import json

import numpy as np
import pytest

from conftest import load_bench
from mjx_declutter import depth_count


@pytest.fixture(scope="module")
def tune():
    return load_bench("tune_depth_count")


def test_grid_puts_the_defaults_first_once(tune):
    a = tune.parser().parse_args(["--out", "x"])
    configs = tune.grid(a)
    assert configs[0] == depth_count.DepthConfig()
    assert len(configs) == len(set(configs)) == len(a.rise) * len(a.jump) * len(a.min_area)
    b = tune.parser().parse_args(["--out", "x", "--rise", "0.02", "--jump", "0.01", "--min-area", "5"])
    assert tune.grid(b) == [depth_count.DepthConfig(), depth_count.DepthConfig(rise=0.02, jump=0.01, min_area=5.0)]


def test_choice_rule(tune):
    assert tune.choose([0.5, 0.7, 0.7, 0.1]) == 1  # the earlier of equals
    assert tune.choose([float("nan"), -0.9]) == 1  # an undefined rho ranks below any defined one
    assert tune.choose([0.3]) == 0


def test_score_by_hand(tune):
    """Four scenes at 60x80 (the table 1 m away, boxes 5 cm nearer): one revealed (1 box -> 2), one hidden
    (2 -> 1), one unchanged, and one where only a 4 px speck appears, which the segmentation does not count. With
    min_area at 20 px^2 of 240x320 (1.25 px here) the speck counts and rho falls short of 1; at 5 px it does not."""
    plane = np.full((60, 80), 1.0, np.float32)
    roi = np.ones_like(plane, bool)
    one, two, speck = plane.copy(), plane.copy(), plane.copy()
    one[10:25, 10:25] = 0.95
    two[10:25, 10:25] = two[10:25, 40:60] = 0.95
    speck[5:7, 5:7] = 0.9
    data = {"scene": np.arange(4), "depth_start": np.stack([one, two, two, plane]),
            "depth_end": np.stack([two, one, two, speck]), "visible_start": np.array([1, 2, 2, 0]),
            "visible_end": np.array([2, 1, 2, 0])}
    default = tune.score(data, "regions", plane, roi, depth_count.DepthConfig())
    strict = tune.score(data, "regions", plane, roi, depth_count.DepthConfig(min_area=5 * 240 * 320 / (60 * 80)))
    assert strict["rho"] == pytest.approx(1.0) and strict["level_mae"] == 0.0 and strict["sign_agreement"] == 1.0
    assert default["rho"] < 0.95 and default["level_mae"] == pytest.approx(1 / 8)
    assert tune.choose([default["rho"], strict["rho"]]) == 1


@pytest.mark.parametrize("argv, message", [
    (["--seed", str(0x5EED_0B5)], "tune_depth_count: error: --seed 99537077 is objects_revealed's held-out key"),
    (["--rise", "-1"], "tune_depth_count: error: --rise must be >= 0.0, got -1"),
    (["--size", "4x4"], "tune_depth_count: error: render size must be at least 8x8, got 4x4"),
])
def test_bad_flag_is_one_line(tune, argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        tune.main(argv + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(message), err
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_quick_run_agrees_with_itself(tune, tmp_path):
    tune.main(["--quick", "--rise", "0.01", "--jump", "0.015", "--min-area", "20", "5", "--out", str(tmp_path / "t")])
    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    report = json.loads((tmp_path / "t.json").read_text())
    assert [float(r["min_area"]) for r in rows] == [20.0, 5.0]
    assert report["training_episodes"] == report["heldout_episodes"] == 8  # 4 scenes x 2 policies, none blown up
    chosen = rows[tune.choose([float(r["rho"]) for r in rows])]
    assert float(chosen["min_area"]) == report["chosen"]["min_area"]
    assert float(rows[0]["level_mae"]) == pytest.approx(report["training"]["default"]["level_mae"])
    assert set(report["heldout"]) == {"default", "chosen"}


def test_grid_tries_each_colour_step_beside_depth_alone(tune):
    a = tune.parser().parse_args(["--out", "x", "--rise", "0.01", "--jump", "0.015", "--min-area", "20",
                                  "--colour", "0.05", "0.1"])
    assert tune.grid(a) == [depth_count.DepthConfig(), depth_count.DepthConfig(colour=0.05),
                            depth_count.DepthConfig(colour=0.1)]


@pytest.fixture(scope="module")
def misses():
    return load_bench("depth_misses")


def test_misses_attribute_a_frame_by_hand(misses):
    """Five objects in a 20x30 frame: objects 0 and 1 share region 1 (merged), object 2 has region 2 and region 3
    holds no object's majority (extra: object 2 cut in two), object 3 shows 3 px that no region covers (missed,
    under min_area 5), object 4 shows 2 px (under min_pixels 3: not visible, so not missed)."""
    seg = np.full((20, 30), -1, np.int16)
    labels = np.zeros((20, 30), np.int32)
    seg[0:5, 0:5], seg[0:5, 5:10] = 0, 1
    labels[0:5, 0:10] = 1
    seg[10:15, 0:10] = 2
    labels[10:15, 0:7], labels[10:15, 7:10] = 2, 3
    seg[18, 20:23] = 3
    seg[18, 25:27] = 4
    got = misses.attribute(labels, seg, n_objects=5, min_pixels=3, min_area=5)
    assert got == {"visible": 4, "regions": 3, "missed": 1, "missed_small": 1, "merged": 1, "extra": 1}


def test_misses_split_an_episode_by_hand(misses):
    """One episode at 60x80: red and green boxes touch at one depth throughout, and a blue box appears apart
    (visible 2 -> 3). The depth regions go 1 -> 2: the pair is one region at both ends (merged 1), so the change
    is right and the level one short. With the colour step the pair is two regions (merged 0): 2 -> 3. An
    episode whose frames do not change is exact too."""
    plane = np.full((60, 80), 1.0, np.float32)
    roi = np.ones_like(plane, bool)
    start, end = plane.copy(), plane.copy()
    seg0, seg1 = np.full((60, 80), -1, np.int16), np.full((60, 80), -1, np.int16)
    start[10:30, 10:30] = start[10:30, 30:50] = 0.95  # objects 0 and 1 touch
    seg0[10:30, 10:30], seg0[10:30, 30:50] = 0, 1
    end[10:30, 10:30] = end[10:30, 30:50] = 0.95
    seg1[10:30, 10:30], seg1[10:30, 30:50] = 0, 1
    end[40:50, 60:70] = 0.95  # object 2 appears apart
    seg1[40:50, 60:70] = 2
    rgb = np.full((60, 80, 3), 128, np.uint8)
    rgb[10:30, 10:30], rgb[10:30, 30:50], rgb[40:50, 60:70] = (200, 40, 40), (40, 200, 40), (40, 40, 200)
    data = {"scene": np.array([0]), "policy": np.array(["sweep"]), "depth_start": start[None],
            "depth_end": end[None], "seg_start": seg0[None], "seg_end": seg1[None], "rgb_start": rgb[None],
            "rgb_end": rgb[None]}
    plain = misses.split(data, plane, roi, depth_count.DepthConfig(), 3, 3)[0]
    assert (plain["revealed"], plain["change"], plain["merged_start"], plain["merged_end"]) == (1, 1, 1, 1)
    coloured = misses.split(data, plane, roi, depth_count.DepthConfig(colour=0.05), 3, 3)[0]
    assert (coloured["regions_start"], coloured["regions_end"], coloured["merged_end"]) == (2, 3, 0)
    hidden = {**data, "depth_end": start[None], "seg_end": seg0[None]}  # the same frames: nothing happens
    s = misses.summarise([plain, misses.split(hidden, plane, roi, depth_count.DepthConfig(), 3, 3)[0]])
    assert s["exact_episodes"] == 2 and s["wrong_sign_episodes"] == 0


def test_misses_refuse_the_held_out_scenes(misses, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        misses.main(["--seed", str(0x5EED_0B5), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err == [f"depth_misses: error: --seed {0x5EED_0B5} is objects_revealed's held-out "
                                         "key: diagnose on other scenes"], err
    assert not list(tmp_path.iterdir())
