"""bench/count_tracking.py and the learned counter (counter.py, bench/train_counter.py): hand-worked statistics,
the counter's file and fit, bad flags, and smoke runs whose outputs must agree with each other."""
import csv
import json

import numpy as np
import pytest
import scipy.stats

from conftest import load_bench
from mjx_declutter import counter


@pytest.fixture(scope="module")
def ct():
    return load_bench("count_tracking")


def test_sign_agreement_by_hand(ct):
    # episodes 0, 1 and 3 changed the visible objects; only episode 0's count moved the same way
    assert ct.sign_agreement([1, -1, 0, 2], [1, 1, 0, -1]) == pytest.approx(1 / 3)
    assert np.isnan(ct.sign_agreement([1, 2], [0, 0]))


def test_summary_matches_scipy(ct):
    rng = np.random.default_rng(0)
    pairs = list(zip(rng.integers(-2, 3, 60), rng.integers(-3, 4, 60)))
    rows = [{"policy": p, "scene": i, "revealed": int(r), "src_change": int(c)}
            for p, half in (("sweep", pairs[:30]), ("random", pairs[30:])) for i, (r, c) in enumerate(half)]
    s = ct.summarise(rows, ["src"], {"src": 2.0, "render": 4.0}, 20)
    rev, ch = [r["revealed"] for r in rows], [r["src_change"] for r in rows]
    assert s["sources"]["src"]["spearman"] == pytest.approx(scipy.stats.spearmanr(ch, rev).statistic)
    sweep = rows[:30]
    assert s["sources"]["src"]["spearman_per_policy"]["sweep"] == pytest.approx(
        scipy.stats.spearmanr([r["src_change"] for r in sweep], [r["revealed"] for r in sweep]).statistic)
    assert s["sources"]["src"]["ms_per_image"] == 100.0 and s["render_ms_per_image"] == 200.0
    assert s["revealed"]["random"] == pytest.approx(np.mean([r["revealed"] for r in rows[30:]]))
    lo, hi = s["sources"]["src"]["spearman_ci95"]
    assert lo < s["sources"]["src"]["spearman"] < hi


def test_scene_bootstrap_by_hand(ct):
    """A count that moves exactly as the objects do has rho 1 in every resample; a constant count has none; and a
    scene's episodes travel together: with every scene's two episodes equal, the interval is the one-episode
    data's, which a bootstrap over episodes would narrow."""
    rows = [{"scene": i, "revealed": i % 3, "src_change": 2 * (i % 3)} for i in range(12) for _ in range(2)]
    assert ct.scene_bootstrap(rows, "src_change") == pytest.approx([1.0, 1.0])
    flat = [{**r, "src_change": 4} for r in rows]
    assert np.isnan(ct.scene_bootstrap(flat, "src_change")).all()
    rng = np.random.default_rng(1)
    one = [{"scene": i, "revealed": int(a), "src_change": int(b)}
           for i, (a, b) in enumerate(zip(rng.integers(-2, 3, 40), rng.integers(-2, 3, 40)))]
    both = [r for r in one for _ in range(2)]
    assert ct.scene_bootstrap(both, "src_change", n_boot=500) == pytest.approx(
        ct.scene_bootstrap(one, "src_change", n_boot=500))


def test_paired_bootstrap_of_two_counts_by_hand(ct):
    """rho(a) - rho(b) on the same resampled scenes: a count against itself differs by 0 in every resample; a
    perfect count against a reversed one by 2; against a noisy one the interval lies inside the two unpaired
    intervals' difference, since both counts see the same scenes."""
    rows = [{"scene": i, "revealed": i % 3, "a": 2 * (i % 3), "b": -(i % 3)} for i in range(12) for _ in range(2)]
    assert ct.scene_bootstrap(rows, "a", minus="a") == pytest.approx([0.0, 0.0])
    assert ct.scene_bootstrap(rows, "a", minus="b") == pytest.approx([2.0, 2.0])
    rng = np.random.default_rng(2)
    noisy = [{"scene": i, "revealed": int(r), "a": int(r) + int(e), "b": int(r) + int(f)}
             for i, (r, e, f) in enumerate(zip(rng.integers(-2, 3, 60), rng.integers(-1, 2, 60),
                                               rng.integers(-3, 4, 60)))]
    lo, hi = ct.scene_bootstrap(noisy, "a", minus="b", n_boot=500)
    (alo, ahi), (blo, bhi) = (ct.scene_bootstrap(noisy, k, n_boot=500) for k in ("a", "b"))
    assert alo - bhi < lo < hi < ahi - blo and lo > 0  # the less noisy count tracks better, paired


@pytest.mark.parametrize("name, argv, message", [
    ("count_tracking", ["--policies", "trained"], "count_tracking: error: --policies trained needs --checkpoint"),
    ("count_tracking", ["--redraw"], "count_tracking: error: --redraw needs the CSV and JSON of an earlier run"),
    ("count_tracking", ["--size", "4x4"], "count_tracking: error: render size must be at least 8x8, got 4x4"),
    ("count_tracking", ["--counter", "/nonexistent.npz"], "count_tracking: error: counter /nonexistent.npz could"),
    ("train_counter", ["--out", "/tmp", "--quick"], "train_counter: error: --out /tmp is a directory"),
    ("train_counter", ["--input-size", "4x4"], "train_counter: error: --input-size must be at least 8x8"),
    ("train_counter", ["--out", "x.npz", "--every", "0"], "train_counter: error: --every must be >= 1, got 0"),
])
def test_bad_flag_is_one_line(name, argv, message, capsys, tmp_path):
    main = load_bench(name).main
    with pytest.raises(SystemExit) as e:
        main(argv + (["--out", str(tmp_path / "o")] if "--out" not in argv else []))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(message), err


def _counting_task(n=256, side=16, seed=0):
    """Images of k in 0..3 bright 3x3 squares on black (RGB and a depth rise channel), labelled k."""
    rng = np.random.default_rng(seed)
    x = np.full((n, side, side, 4), -0.5, np.float32)
    x[..., 3] = 0
    y = rng.integers(0, 4, n)
    for i, k in enumerate(y):
        for c in rng.choice(16, k, replace=False):  # cells of a 4x4 grid: squares never touch
            r, q = 4 * (c // 4), 4 * (c % 4)
            x[i, r:r + 3, q:q + 3] = 0.5
    return x, y


def test_counter_learns_to_count_and_round_trips(tmp_path):
    x, y = _counting_task()
    card = {"size": [16, 16], "channels": [8, 16], "hidden": 16}
    params = counter.fit(x, y, card, steps=600, batch=32, lr=3e-3)
    _, predict = counter.make_count_fn(params, card)
    xv, yv = _counting_task(64, seed=1)
    assert np.mean(predict(xv) == yv) > 0.9  # held-out images of the same task
    path = tmp_path / "c.npz"
    counter.save(str(path), params, card)
    loaded, card2 = counter.load(str(path))
    assert card2 == {**card, "format": counter.FORMAT}
    np.testing.assert_array_equal(counter.make_count_fn(loaded, card2)[1](xv), predict(xv))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="could not be read"):
        counter.load(str(path))


def test_inputs_carry_rgb_and_the_rise():
    rgb = np.zeros((1, 8, 8, 3), np.uint8)
    rgb[0, :4] = 255
    plane = np.full((8, 8), 1.0, np.float32)
    depth = np.full((1, 8, 8), 1.0, np.float32)
    depth[0, 2:4, 2:4] = 0.9  # 10 cm above the table
    depth[0, 6:, 6:] = 0.5  # 50 cm: clipped at RISE_SCALE
    roi = np.ones((8, 8), bool)
    roi[0] = False
    x = counter.inputs(rgb, depth, plane, roi, (8, 8))
    np.testing.assert_allclose(x[0, :4, :, :3], 0.5)
    np.testing.assert_allclose(x[0, 4:, :, :3], -0.5)
    np.testing.assert_allclose(x[0, 2:4, 2:4, 3], 0.1 / counter.RISE_SCALE, rtol=1e-5)
    np.testing.assert_allclose(x[0, 6:, 6:, 3], 1.0)
    assert x[0, 0, :, 3].max() == 0 and x[0, 4:6, :6, 3].max() == 0


@pytest.mark.slow
def test_a_shipped_policy_plays_as_objects_revealed_plays_it(ct, tmp_path, monkeypatch):
    """--pretrained declutter-camera: its episodes begin with the depth-region count it trained on, as in
    objects_revealed, an independent bench: the same two scenes end with the same visible objects and contours."""
    monkeypatch.chdir(tmp_path)
    ct.objects_revealed.main(["--quick", "--pretrained", "declutter-camera", "--policies", "trained", "--scenes", "2"])
    want = list(csv.DictReader(open(tmp_path / "objects_revealed-declutter-camera" / "objects_revealed.csv")))
    ct.main(["--quick", "--pretrained", "declutter-camera", "--policies", "trained", "--scenes", "2",
             "--out", str(tmp_path / "t")])
    got = list(csv.DictReader(open(tmp_path / "t.csv")))
    assert [r["policy"] for r in got] == ["trained", "trained"]
    assert [int(r["seen_start"]) for r in got] == [int(r["depth_regions_start"]) for r in got]  # in its first obs
    for w, g in zip(want, got, strict=True):
        assert (int(g["visible_start"]), int(g["visible_end"])) == (int(w["visible_start"]), int(w["visible_end"]))
        assert (int(g["hed@60x80_start"]), int(g["hed@60x80_end"])) == (int(w["contours_start"]),
                                                                       int(w["contours_end"]))


@pytest.mark.slow
def test_train_counter_levels_label_the_levels_scenes(tmp_path):
    """--levels 3: every frame comes from a 3-object scene, so no label exceeds 3 (`multi`'s frames show about 9),
    and the counter's card names the level."""
    load_bench("train_counter").main(["--quick", "--levels", "3", "--episodes", "2", "--steps", "5",
                                      "--out", str(tmp_path / "c.npz")])
    report = json.loads((tmp_path / "c.json").read_text())
    assert report["levels"] == [3] and report["episodes"] == 4
    assert 1 <= report["label_range"][0] <= report["label_range"][1] <= 3
    assert counter.load(str(tmp_path / "c.npz"))[1]["levels"] == [3]


@pytest.mark.slow
def test_quick_runs_agree_with_themselves(ct, tmp_path):
    """train_counter --quick writes a counter that count_tracking --quick reads as 'learned'; every change in the
    CSV is end − start, and the JSON's Spearman is the CSV's."""
    load_bench("train_counter").main(["--quick", "--episodes", "2", "--steps", "5", "--out", str(tmp_path / "c.npz")])
    report = json.loads((tmp_path / "c.json").read_text())
    assert report["frames"] > 0 and report["size"] == [30, 40]
    ct.main(["--quick", "--policies", "sweep", "--counter", str(tmp_path / "c.npz"), "--out", str(tmp_path / "t")])
    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    summary = json.loads((tmp_path / "t.json").read_text())
    assert len(rows) == 4 and set(summary["sources"]) == {"hed@60x80", "canny", "depth_regions", "depth_edges",
                                                          "depth_regions_fine", "learned"}
    for r in rows:
        assert int(r["revealed"]) == int(r["visible_end"]) - int(r["visible_start"])
        for src in summary["sources"]:
            assert int(r[f"{src}_change"]) == int(r[f"{src}_end"]) - int(r[f"{src}_start"])
    rev = [int(r["revealed"]) for r in rows]
    for src, s in summary["sources"].items():
        ch = [int(r[f"{src}_change"]) for r in rows]
        want = scipy.stats.spearmanr(ch, rev).statistic if len(set(ch)) > 1 and len(set(rev)) > 1 else None
        assert (np.isnan(s["spearman"]) if want is None else s["spearman"] == pytest.approx(want))
        assert (tmp_path / f"t_{src.replace('@', '_')}.png").exists()
    # --redraw plays nothing and gives the same statistics and plots again from the CSV and JSON
    for png in tmp_path.glob("t_*.png"):
        png.unlink()
    ct.main(["--redraw", "--out", str(tmp_path / "t")])
    again = json.loads((tmp_path / "t.json").read_text())
    for src, s in summary["sources"].items():
        assert again["sources"][src]["spearman"] == pytest.approx(s["spearman"], nan_ok=True)
        assert again["sources"][src]["ms_per_image"] == pytest.approx(s["ms_per_image"])
        assert (tmp_path / f"t_{src.replace('@', '_')}.png").exists()
    assert again["device"] == summary["device"] and again["scenes"] == summary["scenes"]
