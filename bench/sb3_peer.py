"""The peer, measured in the project: Stable-Baselines3's DDPG + HerReplayBuffer against this project's trainer on
push, one after the other in one run on the same host: env steps/s while training, and the wall-clock and env
steps each takes to --target test success, each capped at --max-minutes. Every EnvConfig / TrainConfig flag of the
train command is accepted too; this script's defaults are --num-envs 8 --n-cycles 10 --n-batches 160 --n-test 2
--target-every 40 (the one-worker HER reference's cadence: 0.4 updates of 256 per env step, a target update every
40; the help shows the train command's defaults).

    taskset -c 1 python bench/sb3_peer.py --max-minutes 10                       # RESULTS.md's run, on one core
    python bench/sb3_peer.py --num-envs 2 --n-cycles 1 --n-batches 2 --n-test 1 --episode-length 5 \
        --max-minutes 0.1 --out /tmp/peer.json                                   # a smoke run

Both learners take the HER reference's hyper-parameters (Andrychowicz et al. 2017, baselines ``her`` for
FetchPush) from the one TrainConfig: 3×256 ReLU nets, Adam 1e-3, γ = 1 − 1/T = 0.98, τ = 1 − polyak = 0.05,
batches of 256, a 1e6 buffer, Gaussian noise 0.2, HER 'future' with k = 4. SB3 trains one env,
``gym.make("MjxDeclutter/Push-v0")`` (mjx_declutter/gym.py) in a DummyVecEnv and VecNormalize, with
--sb3-train-episodes episodes between its trainings and as many gradient steps as keep its updates per env step
equal to ours. What SB3 cannot match is SB3_DIFFERENCES, also written to the JSON.

Test success, both: the share of N = n_test × num_envs deterministic test episodes that end at the goal (valid
episodes only: a physics blow-up is left out), after every n_cycles × num_envs episodes of training. Ours tests
inside its compiled epoch, so its wall-clock includes the tests; SB3's tests run on the vector env of N envs and
are timed apart. Ours' compile, and the first jitted calls of SB3's env, are reported apart too. On a host where
another job holds a core, pin the run to a free one (taskset): torch's intra-op threads stall each other when a
core is taken, and SB3 then runs several times slower (RESULTS.md, "Stable-Baselines3 peer (CPU)").
"""
from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, job  # noqa: E402
from mjx_declutter.config import option  # noqa: E402

PROG = "sb3_peer"
# The one-worker reference's cadence (40 updates of 256 per 2 episodes of 50 steps) in 8 envs; flags given override.
DEFAULTS = ("--num-envs", "8", "--n-cycles", "10", "--n-batches", "160", "--n-test", "2", "--target-every", "40")
GYM_IDS = {"push": "Push-v0", "reach": "Reach-v0"}  # tasks whose reward reads no info (SB3's HER copies none)
SB3_STRATEGIES = ("future", "final", "episode")
VERSIONS = ("torch", "stable-baselines3", "gymnasium", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy")
SB3_DIFFERENCES = (
    "no random actions: the reference (and ours) replaces 30% of exploring actions by uniform ones (random_eps "
    "0.3); SB3's ActionNoise only adds noise to the policy's action",
    "no action L2 term (the reference's action_l2 1.0 on the actor's (action/max_u)^2)",
    "no clip of the critic target to [-1/(1-gamma), 0]",
    "the target nets move by tau 0.05 after every gradient step; the reference's (and ours, --target-every 40) "
    "after every 40",
    "the observation normaliser is VecNormalize: running statistics of the visited observations and goals, "
    "updated every env step, std floored as sqrt(var + norm_eps^2), clipped to +-norm_clip; the reference's "
    "statistics include the relabelled goals and floor the std at norm_eps",
    "one worker: the reference's 19 MPI workers average their gradients (19 x 256 samples per update)",
    "transitions of a blown-up episode are stored and learnt from; ours leaves them out",
    "HER relabels the first 80% of each minibatch; ours draws which samples to relabel at random",
)


@dataclasses.dataclass(frozen=True)
class Peer:
    target: float = option(0.9, "test success rate that stops a trainer")
    max_minutes: float = option(20.0, "wall-clock cap on each trainer's training (compile and SB3's tests excluded)")
    only: str = option("", "run one trainer only: ours or sb3 (default: both)")
    sb3_train_episodes: int = option(2, "SB3 trains after every this many episodes (the reference: 2)")
    sb3_normalize: bool = option(True, "SB3 normalises observations and goals with VecNormalize (the reference "
                                 "normalises them)")
    out: str = option("bench/results/sb3_peer_cpu.json", "JSON output path")


def check(env_cfg, cfg, peer: Peer) -> None:
    """The peer's own flags, and what SB3 cannot take, before anything is built: a ValueError names the flag."""
    if not 0 < peer.target <= 1:
        raise ValueError(f"--target must be in (0, 1], got {peer.target}")
    cli.check_number("--max-minutes", peer.max_minutes, 0, strict=True)
    cli.check_number("--sb3-train-episodes", peer.sb3_train_episodes, 1)
    if peer.only not in ("", "ours", "sb3"):
        raise ValueError(f"--only must be ours or sb3, got {peer.only!r}")
    cli.check_writable(peer.out, "--out")
    if env_cfg.task not in GYM_IDS:
        raise ValueError(f"--task {env_cfg.task!r}: the peer runs the tasks of {sorted(GYM_IDS)}")
    if peer.only == "ours":
        return
    for module in ("stable_baselines3", "torch", "gymnasium"):
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"the SB3 peer needs {module}, which is not installed: pip install -e '.[peers]'")
    k = peer.sb3_train_episodes
    if (cfg.n_batches * k) % cfg.num_envs or (cfg.n_cycles * cfg.num_envs) % k:
        raise ValueError(f"--n-batches {cfg.n_batches} x --sb3-train-episodes {k} must be a multiple of --num-envs "
                         f"{cfg.num_envs}, and n_cycles x num_envs ({cfg.n_cycles * cfg.num_envs}) of {k}, so that "
                         "SB3 updates as often per env step as ours and is tested after the same env steps")
    if cfg.lr_actor != cfg.lr_critic:
        raise ValueError(f"SB3 takes one learning rate: --lr-actor {cfg.lr_actor} and --lr-critic {cfg.lr_critic}")
    if cfg.noise != "gaussian" or cfg.max_u != 1.0:
        raise ValueError("SB3's DDPG explores with Gaussian noise on actions in [-1, 1]: --noise gaussian, --max-u 1")
    if cfg.her not in SB3_STRATEGIES:
        raise ValueError(f"--her {cfg.her!r}: SB3's HER strategies are {', '.join(SB3_STRATEGIES)}")


def machine() -> dict:
    """The host: CPU model and cores, and the versions of the packages measured."""
    model = platform.processor()
    if os.path.exists("/proc/cpuinfo"):
        names = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
        model = names[0] if names else model
    versions = {}
    for name in VERSIONS:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return {"cpu": model, "cores": os.cpu_count(), "cores_used": len(os.sched_getaffinity(0)),  # taskset -c narrows it
            "python": platform.python_version(),
            "jax_device": jax.devices()[0].device_kind, "versions": versions}


def outcome(rows: list[dict], target: float) -> dict:
    """A trainer's figures from its test rows: the first row at the target (or none), its best and its rate."""
    reached = next((r for r in rows if r["success_rate"] >= target), None)
    best = max(rows, key=lambda r: r["success_rate"])
    last = rows[-1]
    return {"reached": reached is not None, "env_steps_to_target": reached and reached["env_steps"],
            "wall_s_to_target": reached and reached["wall_s"], "best_success": best["success_rate"],
            "best_at_env_steps": best["env_steps"], "env_steps": last["env_steps"], "updates": last["updates"],
            "wall_s": last["wall_s"], "env_steps_per_s": last["env_steps"] / last["wall_s"], "curve": rows}


def _row(name: str, env_steps: int, updates: int, wall_s: float, success: float, **extra) -> dict:
    row = {"env_steps": env_steps, "updates": updates, "wall_s": round(wall_s, 2), "success_rate": success,
           "load_1min": os.getloadavg()[0], **extra}  # above the cores: something else ran beside the trainer
    print(json.dumps({"trainer": name, **row}), flush=True)
    return row


def train_ours(env_cfg, cfg, peer: Peer) -> dict:
    """This project's learner, driven as bench/push_to_success.py drives it: compiled epochs until the target or
    the cap."""
    from mjx_declutter.ddpg_her import make_train
    from mjx_declutter.env import make_env
    trainer = make_train(make_env(env_cfg, num_envs=cfg.num_envs), cfg)
    ts = trainer.init(jax.random.PRNGKey(cfg.seed))
    t0 = time.perf_counter()
    epoch = trainer.epoch.lower(ts).compile()
    compile_s = time.perf_counter() - t0
    print(f"ours: compile {compile_s:.1f} s", flush=True)
    rows, start = [], time.perf_counter()
    while not rows or (rows[-1]["success_rate"] < peer.target and rows[-1]["wall_s"] < 60 * peer.max_minutes):
        ts, m = epoch(ts)
        m = jax.device_get(m)
        rows.append(_row("ours", int(ts.env_steps), int(ts.updates), time.perf_counter() - start,
                         float(m["success_rate"]), train_success_rate=float(m["train/success_rate"])))
    return {"compile_s": compile_s, **outcome(rows, peer.target)}


def sb3_settings(env_cfg, cfg, peer: Peer) -> dict:
    """SB3's DDPG + HER of the one TrainConfig: the reference's values, and ours' updates per env step."""
    horizon = env_cfg.episode_length
    return {"net_arch": [cfg.hidden] * cfg.layers, "activation": "relu", "learning_rate": cfg.lr_actor,
            "gamma": cfg.gamma if cfg.gamma is not None else 1.0 - 1.0 / horizon, "tau": 1.0 - cfg.polyak,
            "batch_size": cfg.batch_size, "buffer_size": cfg.buffer_size, "action_noise_std": cfg.noise_eps,
            "n_sampled_goal": cfg.replay_k, "goal_selection_strategy": cfg.her, "learning_starts": 0,
            "train_freq": [peer.sb3_train_episodes, "episode"],
            "gradient_steps": cfg.n_batches * peer.sb3_train_episodes // cfg.num_envs,
            "vec_normalize": {"clip_obs": cfg.norm_clip, "epsilon": cfg.norm_eps ** 2} if peer.sb3_normalize else None,
            "device": "cpu"}


def _gym_envs(env_cfg, tests: int):
    """The training env (gym.make of the task's id) and the test vector env of `tests` envs, both of env_cfg."""
    import gymnasium as gym

    from mjx_declutter import gym as mjx_gym
    base = mjx_gym.env_config(env_cfg.preset)
    overrides = {f.name: getattr(env_cfg, f.name) for f in dataclasses.fields(env_cfg)
                 if getattr(env_cfg, f.name) != getattr(base, f.name)}
    name = f"{mjx_gym.NAMESPACE}/{GYM_IDS[env_cfg.task]}"
    env, tests = gym.make(name, **overrides), gym.make_vec(name, num_envs=tests, **overrides)
    if env.unwrapped.env.cfg != env_cfg:
        raise RuntimeError(f"{name} with {overrides} is not the config our trainer runs")
    return env, tests


def sb3_model(env, s: dict, seed: int):
    """(DDPG with a HerReplayBuffer over `env` wrapped as SB3 needs, its VecNormalize or None)."""
    import torch
    from stable_baselines3 import DDPG, HerReplayBuffer
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    venv, norm = DummyVecEnv([lambda: Monitor(env)]), None
    if s["vec_normalize"]:
        venv = norm = VecNormalize(venv, norm_obs=True, norm_reward=False, gamma=s["gamma"], **s["vec_normalize"])
    size = env.action_space.shape[0]
    model = DDPG("MultiInputPolicy", venv, learning_rate=s["learning_rate"], buffer_size=s["buffer_size"],
                 learning_starts=s["learning_starts"], batch_size=s["batch_size"], tau=s["tau"], gamma=s["gamma"],
                 train_freq=tuple(s["train_freq"]), gradient_steps=s["gradient_steps"],
                 action_noise=NormalActionNoise(np.zeros(size), s["action_noise_std"] * np.ones(size)),
                 replay_buffer_class=HerReplayBuffer,
                 replay_buffer_kwargs={"n_sampled_goal": s["n_sampled_goal"],
                                       "goal_selection_strategy": s["goal_selection_strategy"]},
                 policy_kwargs={"net_arch": s["net_arch"], "activation_fn": torch.nn.ReLU}, seed=seed,
                 device=s["device"], verbose=0)
    return model, norm


def sb3_test(model, norm, tests, horizon: int, seed: int) -> tuple[float, int]:
    """(success rate over the valid episodes, blown-up episodes) of one deterministic episode in each test env."""
    obs, _ = tests.reset(seed=seed)
    blown = np.zeros(tests.num_envs, bool)
    for _ in range(horizon):
        action, _ = model.predict(norm.normalize_obs(obs) if norm else obs, deterministic=True)
        obs, _, _, _, info = tests.step(action)
        blown |= info["blowup"]
    valid = ~blown
    return (float(info["is_success"][valid].mean()) if valid.any() else 0.0), int(blown.sum())


def _warm_up(env, tests, s: dict, steps: int = 50) -> float:
    """The first jitted calls of the gym envs (reset, step, HER's compute_reward at its batch shape), then the mean
    seconds of `steps` random steps of the training env; the persistent cache makes the first calls cheap."""
    env.reset(seed=0)
    env.step(env.action_space.sample())
    virtual = int((1 - 1 / (s["n_sampled_goal"] + 1)) * s["batch_size"])  # HerReplayBuffer.sample's split
    goals = np.zeros((virtual, env.observation_space["desired_goal"].shape[0]), np.float32)
    env.unwrapped.compute_reward(goals, goals, [{}] * virtual)
    tests.reset(seed=0)
    tests.step(np.zeros(tests.action_space.shape, np.float32))
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(env.action_space.sample())
    return (time.perf_counter() - t0) / steps


def train_sb3(env_cfg, cfg, peer: Peer) -> dict:
    """SB3's DDPG + HER in chunks of one epoch's env steps (model.learn goes on where it stopped), tested between."""
    import torch
    s = sb3_settings(env_cfg, cfg, peer)
    horizon, chunk = env_cfg.episode_length, cfg.n_cycles * cfg.num_envs * env_cfg.episode_length
    t0 = time.perf_counter()
    env, tests = _gym_envs(env_cfg, cfg.n_test * cfg.num_envs)
    step_s = _warm_up(env, tests, s)
    model, norm = sb3_model(env, s, cfg.seed)
    first_calls_s = time.perf_counter() - t0
    print(f"sb3: first calls {first_calls_s:.1f} s, a gym env step {1e3 * step_s:.1f} ms", flush=True)
    update_s = [0.0]
    train = model.train

    def timed_train(*args, **kwargs):
        t = time.perf_counter()
        train(*args, **kwargs)
        update_s[0] += time.perf_counter() - t

    model.train = timed_train
    rows, train_s, test_s = [], 0.0, 0.0
    while not rows or (rows[-1]["success_rate"] < peer.target and rows[-1]["wall_s"] < 60 * peer.max_minutes):
        t = time.perf_counter()
        model.learn(chunk, reset_num_timesteps=False)
        train_s += time.perf_counter() - t
        t = time.perf_counter()
        success, blown = sb3_test(model, norm, tests, horizon, seed=cfg.seed + 1 + len(rows))
        test_s += time.perf_counter() - t
        rows.append(_row("sb3", int(model.num_timesteps), int(model._n_updates), train_s, success, blown=blown))
    return {"first_calls_s": first_calls_s, "gym_step_ms": 1e3 * step_s, "update_s": update_s[0], "test_s": test_s,
            "torch_threads": torch.get_num_threads(), "settings": s, **outcome(rows, peer.target)}


def table(results: dict, target: float) -> str:
    """The markdown table of RESULTS.md's section, one row per trainer."""
    lines = [f"| trainer | env steps/s | compile s | env steps | updates | wall s | {target} reached | best success |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        compile_s = r.get("compile_s", r.get("first_calls_s"))
        reached = (f"{r['env_steps_to_target']:,} steps, {r['wall_s_to_target']:.0f} s" if r["reached"]
                   else "not reached")
        lines.append(f"| {name} | {r['env_steps_per_s']:,.0f} | {compile_s:.1f} | {r['env_steps']:,} | "
                     f"{r['updates']:,} | {r['wall_s']:.0f} | {reached} | {r['best_success']:.2f} at "
                     f"{r['best_at_env_steps']:,} steps |")
    return "\n".join(lines)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    env_cfg, cfg, peer = job.bench_configs(PROG, __doc__.split("\n\n")[0], Peer, [*DEFAULTS, *argv], check=check)
    cli.compile_cache()
    summary = {"machine": machine(), "target": peer.target, "max_minutes": peer.max_minutes,
               "test_episodes": cfg.n_test * cfg.num_envs, "epoch_env_steps": cfg.n_cycles * cfg.num_envs *
               env_cfg.episode_length, "train": dataclasses.asdict(cfg), "env": dataclasses.asdict(env_cfg),
               "sb3_differences": list(SB3_DIFFERENCES), "results": {}}
    print(f"{summary['machine']['cpu']}, {summary['machine']['cores']} cores; task {env_cfg.task}, "
          f"{summary['test_episodes']} test episodes every {summary['epoch_env_steps']} env steps", flush=True)
    out = Path(peer.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for name, train in (("ours", train_ours), ("sb3", train_sb3)):
        if peer.only in ("", name):
            summary["results"][name] = train(env_cfg, cfg, peer)
            out.write_text(json.dumps(summary, indent=1))  # after each trainer: a killed run keeps the first
    print(table(summary["results"], peer.target))
    res = summary["results"]
    if len(res) == 2:
        print(f"ours / sb3 env steps/s: {res['ours']['env_steps_per_s'] / res['sb3']['env_steps_per_s']:.1f}x")
    print(f"wrote {out}")
    return summary


if __name__ == "__main__":
    main()
