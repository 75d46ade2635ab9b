"""Check before work (issue 33, item 4): every bench and experiment script refuses a bad flag or an unwritable output
path in one line on stderr, `PROG: error: --flag must be ..., got X`, with exit status 2, before it builds an env,
compiles or trains. Each case runs the script's main(argv) in-process with its expensive calls replaced by
pytest.fail, so a check that came after the work would fail the test rather than take minutes."""
import importlib.util
import os
import sys

import pytest

from conftest import load_bench
from mjx_declutter import checkpoint, cli, runner
from mjx_declutter import env as env_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))

import common  # noqa: E402
import objects_revealed  # noqa: E402
import select_epoch  # noqa: E402


def _no_work(*args, **kwargs):
    pytest.fail("the script began its work before checking its flags")


# Per script: the module and the (object, attribute) pairs whose call is the start of its work.
def _bench(name, *attrs):
    mod = load_bench(name)
    return mod, [(mod, a) for a in attrs]


def _script(name):
    if name == "objects_revealed":
        return objects_revealed, [(checkpoint, "load_checkpoint"), (env_lib, "DeclutterEnv")]
    if name == "select_epoch":
        return select_epoch, [(objects_revealed, "main")]
    learner = [(env_lib, "make_env")]  # imported inside main
    table = {
        "env_throughput": ("make_env", "bench_mjx", "bench_c"),
        "contact_budget": ("make_env", "measure_c", "measure_warp"),
        "contours_vs_visible": ("DeclutterEnv",),
        "substeps": ("make_env",),
        "hed_throughput": ("matmul_rate",),
        "render_throughput": ("make_env",),
        "determinism": ("run",),
        "merge_revealed": ("DeclutterEnv",),
        "kill_resume": ("train_cmd",),
        "declutter_throughput": ("point",),
    }
    if name in table:
        return _bench(name, *table[name])
    mod = load_bench(name)
    extra = {"clone_gap": [(checkpoint, "load_checkpoint")], "long_run": [(runner, "run")]}
    return mod, learner + extra.get(name, [])


def _run(monkeypatch, capsys, name, argv):
    mod, work = _script(name)
    for obj, attr in work:
        monkeypatch.setattr(obj, attr, _no_work)
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, err


@pytest.fixture
def paths(tmp_path):
    """A file (where a folder is expected, or above an output) and an existing folder (where a file is expected)."""
    (tmp_path / "file").write_text("keep")
    (tmp_path / "folder").mkdir()
    (tmp_path / "run").mkdir()  # an existing dir for --checkpoint
    return tmp_path


PROGS = {"objects_revealed": "experiments/objects_revealed.py", "select_epoch": "experiments/select_epoch.py",
         "merge_revealed": "bench/merge_revealed.py"}
CASES = [  # script, argv, the message after "PROG: error: "
    # the known failures
    ("env_throughput", ["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    ("env_throughput", ["--num-envs", "4", "-1"], "--num-envs must be >= 1, got -1"),
    ("env_throughput", ["--steps", "0"], "--steps must be >= 1, got 0"),
    ("env_throughput", ["--repeats", "0"], "--repeats must be >= 1, got 0"),
    ("env_throughput", ["--c-threads", "0"], "--c-threads must be >= 1, got 0"),
    ("env_throughput", ["--ray-count", "-1"], "--ray-count must be >= 0, got -1"),
    ("env_throughput", ["--out", "{tmp}/file/x.json"],
     "--out {tmp}/file/x.json: {tmp}/file is a file, not a directory"),
    ("env_throughput", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("objects_revealed", ["--scenes", "0"], "--scenes must be >= 2, got 0"),
    ("objects_revealed", ["--render-height", "0"],
     "--render-height must be >= 8, got 0"),
    ("objects_revealed", ["--render-width", "0"],
     "--render-width must be >= 8, got 0"),
    ("objects_revealed", ["--episode-length", "0"],
     "--episode-length must be >= 1, got 0"),
    ("objects_revealed", ["--batch", "0"], "--batch must be >= 1, got 0"),
    ("objects_revealed", ["--scene-key", "-1"], "--scene-key must be >= 0, got -1"),
    ("objects_revealed", ["--checkpoint", "{tmp}/run", "--out", "{tmp}/file"],
     "--out {tmp}/file is a file, not a directory"),
    ("objects_revealed", ["--baselines", "{tmp}/none"],
     "--baselines {tmp}/none: no such directory"),
    ("select_epoch", ["--checkpoint", "{tmp}/run", "--scene-key", "5", "--out", "{tmp}/o"],
     "--checkpoint {tmp}/run holds no checkpoint (--checkpoint takes a train "
     "run's logdir)"),
    ("select_epoch", ["--checkpoint", "{tmp}/run", "--scene-key", "5", "--out", "{tmp}/o", "--scenes", "1"],
     "--scenes must be >= 2, got 1"),
    # every other script
    ("kill_resume", ["--kills", "-1"], "--kills must be >= 0, got -1"),
    ("kill_resume", ["--sigints", "-2"], "--sigints must be >= 0, got -2"),
    ("kill_resume", ["--kills", "0"], "--kills 0 with --sigints 0 interrupts nothing"),
    ("kill_resume", ["--epochs", "1"], "--epochs must be >= 2, got 1"),
    ("kill_resume", ["--workdir", "{tmp}/file"], "--workdir {tmp}/file is a file, not a directory"),
    ("kill_resume", ["--workdir", "{tmp}"], "--workdir {tmp} holds 3 entries that are not an earlier kill_resume "
     "run's, which it would remove"),
    ("contact_budget", ["--episodes", "0"], "--episodes must be >= 1, got 0"),
    ("contact_budget", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("contact_budget", ["--warp-envs", "0"], "--warp-envs must be >= 1, got 0"),
    ("contact_budget", ["--warp-steps", "0"], "--warp-steps must be >= 1, got 0"),
    ("contact_budget", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("contours_vs_visible", ["--levels", "3", "0"], "--levels must be >= 1, got 0"),
    ("contours_vs_visible", ["--levels", "99"], "--levels 99: the spawn area holds"),
    ("contours_vs_visible", ["--scenes", "0"], "--scenes must be >= 1, got 0"),
    ("contours_vs_visible", ["--height", "4"], "--height must be >= 8, got 4"),
    ("contours_vs_visible", ["--canny", "-1", "5"], "--canny must be >= 0, got -1"),
    ("contours_vs_visible", ["--out", "{tmp}/file/cv"],
     "--out {tmp}/file/cv.csv: {tmp}/file is a file, not a directory"),
    ("substeps", ["--seeds", "0"], "--seeds must be >= 1, got 0"),
    ("substeps", ["--steps", "0"], "--steps must be >= 1, got 0"),
    ("substeps", ["--settings", "5x0"],
     "--settings must be timestep (ms) x substeps, e.g. 5x8, with both > 0, got 5x0"),
    ("substeps", ["--mjx", "nanx8"],
     "--mjx must be timestep (ms) x substeps, e.g. 5x8, with both > 0, got nanx8"),
    ("substeps", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("hed_throughput", ["--batch", "0"], "--batch must be >= 1, got 0"),
    ("hed_throughput", ["--iters", "0"], "--iters must be >= 1, got 0"),
    ("hed_throughput", ["--chunk", "0"], "--chunk must be >= 1, got 0"),
    ("hed_throughput", ["--matmul-n", "0"], "--matmul-n must be >= 1, got 0"),
    ("hed_throughput", ["--render-frames", "-1"], "--render-frames must be >= 0, got -1"),
    ("hed_throughput", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("render_throughput", ["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    ("render_throughput", ["--iters", "0"], "--iters must be >= 1, got 0"),
    ("render_throughput", ["--egl-envs", "0"], "--egl-envs must be >= 1, got 0"),
    ("render_throughput", ["--compare", "{tmp}/folder"],
     "--compare {tmp}/folder is a directory, not a file"),
    ("scripted_push", ["--resets", "0"], "--resets must be >= 1, got 0"),
    ("scripted_push", ["--timestep", "nan"], "--timestep must be finite and > 0, got nan"),
    ("scripted_push", ["--substeps", "0"], "--substeps must be >= 1, got 0"),
    ("scripted_push", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("clone_gap", ["--checkpoint", "{tmp}/run", "--epoch", "0"], "--epoch must be >= 1, got 0"),
    ("clone_gap", ["--checkpoint", "{tmp}/run", "--out", "{tmp}/folder"],
     "--out {tmp}/folder is a directory, not a file"),
    ("long_run", ["--minutes", "0"], "--minutes must be > 0, got 0"),
    ("long_run", ["--minutes", "inf"], "--minutes must be finite and > 0, got inf"),
    ("long_run", ["--flat-mb", "nan"], "--flat-mb must be finite and >= 0, got nan"),
    ("long_run", ["--logdir", "{tmp}/file"], "--logdir {tmp}/file is a file, not a directory"),
    ("long_run", ["--logdir", "{tmp}/lr", "--", "--num-envs", "0"], "--num-envs must be > 0, got 0"),
    ("determinism", ["--workdir", "{tmp}/file"], "--workdir {tmp}/file is a file, not a directory"),
    ("determinism", ["--workdir", "{tmp}/det", "--", "--num-envs", "0"],
     "--num-envs must be > 0, got 0"),
    ("merge_revealed", ["{tmp}/file", "{tmp}/folder"],
     "OUT {tmp}/file is a file, not a directory"),
    ("push_to_success", ["--target", "nan"], "--target must be in (0, 1], got nan"),
    ("push_to_success", ["--max-epochs", "0"], "--max-epochs must be >= 1, got 0"),
    ("push_to_success", ["--replot", "{tmp}/none.csv"], "--replot {tmp}/none.csv: no such CSV"),
    ("push_to_success", ["--out", "{tmp}/file/p"],
     "--out {tmp}/file/p.csv: {tmp}/file is a file, not a directory"),
    ("train_throughput", ["--num-envs-list", "2", "0"], "--num-envs-list must be >= 1, got 0"),
    ("train_throughput", ["--repeats", "0"], "--repeats must be >= 1, got 0"),
    ("train_throughput", ["--out", "{tmp}/folder"],
     "--out {tmp}/folder is a directory, not a file"),
    ("train_throughput", ["--runs-list", "1", "0"], "--runs-list must be >= 1, got 0"),
    ("declutter_throughput", ["--num-envs-list", "0"], "--num-envs-list must be >= 1, got 0"),
    ("declutter_throughput", ["--runs-list", "0"], "--runs-list must be >= 1, got 0"),
    ("declutter_throughput", ["--epochs", "1"], "--epochs must be >= 2, got 1"),
    ("declutter_throughput", ["--vary", "her=future,later"], "--vary 'her=future,later': 'later' is not one of"),
    ("declutter_throughput", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
    ("scaling", ["--repeats", "0"], "--repeats must be >= 1, got 0"),
    ("scaling", ["--out", "{tmp}/folder"], "--out {tmp}/folder is a directory, not a file"),
]


@pytest.mark.parametrize("name, argv, message", CASES, ids=[f"{c[0]} {' '.join(c[1])}" for c in CASES])
def test_bad_flag_is_one_line_before_any_work(name, argv, message, paths, monkeypatch, capsys):
    tmp = str(paths)
    before = sorted(os.listdir(tmp))
    code, err = _run(monkeypatch, capsys, name, [a.replace("{tmp}", tmp) for a in argv])
    prog = PROGS.get(name, name)
    assert code == 2 and len(err) == 1 and err[0].startswith(f"{prog}: error: " + message.replace("{tmp}", tmp)), err
    assert sorted(os.listdir(tmp)) == before and (paths / "file").read_text() == "keep"  # nothing written


@pytest.mark.parametrize("name, flag", [("env_throughput", ["--impl", "jax", "warp"]), ("contact_budget", ["--warp"])])
def test_warp_without_warp_lang_names_the_package(name, flag, monkeypatch, capsys):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda m, *a: None if m == "warp" else find_spec(m, *a))
    code, err = _run(monkeypatch, capsys, name, flag)
    assert code == 2 and err == [f"{name}: error: {flag[-1] if name == 'contact_budget' else '--impl warp'} needs the "
                                 "warp-lang package, which is not installed (pip install warp-lang)"], err


@pytest.mark.parametrize("argv, message", [
    (["--out", "{tmp}/file"], "--out {tmp}/file is a file, not a directory"),
    (["--seeds", "0"], "--seeds must be >= 1, got 0"),
    (["--jobs", "0"], "--jobs must be >= 1, got 0"),
])
def test_experiment_grid_flags(argv, message, paths, capsys):
    """experiments/common.parse: the flags every exp1-exp6 script shares."""
    tmp = str(paths)
    with pytest.raises(SystemExit) as e:
        common.parse("exp1_rewards", "doc", ["a"], [a.replace("{tmp}", tmp) for a in argv])
    assert e.value.code == 2
    assert capsys.readouterr().err == f"experiments/exp1_rewards.py: error: {message.replace('{tmp}', tmp)}\n"


def test_types_and_writable_checks():
    assert cli.at_least(1)("3") == 3 and cli.positive_float("0.5") == 0.5 and cli.finite_float("-2") == -2.0
    for parse, text, message in [(cli.at_least(1), "0", "must be >= 1, got 0"),
                                 (cli.positive_float, "-1", "must be > 0, got -1"),
                                 (cli.finite_float, "nan", "must be finite, got nan")]:
        with pytest.raises(Exception, match=message):
            parse(text)
    with pytest.raises(ValueError, match="invalid literal"):
        cli.at_least(1)("1.5")  # argparse's "invalid int value: '1.5'"
    with pytest.raises(ValueError, match="--x must be > 0, got 0"):
        cli.check_number("--x", 0, 0, strict=True)
    cli.check_writable("/tmp/flag-checks/new/deeper/out.json", "--out")  # folders the writer will create
    assert not os.path.exists("/tmp/flag-checks/new")
