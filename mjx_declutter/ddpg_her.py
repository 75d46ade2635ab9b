"""DDPG + HER (+ NoisyNet) as one compiled training epoch (thesis §6.2.1, §6.2.3, §6.2.4, Algorithms 1–3).

``make_train(env, cfg)`` returns a ``Trainer`` of three jitted functions and the policy they act with:

    init(key) -> TrainingState
    epoch(ts) -> (ts, metrics)   # n_cycles × [roll out all envs → store → n_batches updates → target update],
                                 # then one deterministic test rollout: success_rate, return (+ train/… means)
    chunk(ts, start, k), finish  # the same epoch in calls of k cycles (the host loop checks signals between)
    evaluate(ts) -> metrics      # the test rollout alone, for use outside training
    policy                       # make_policy(env, cfg): what the perception loop, play and the evaluations run

``env`` is built for ``cfg.num_envs`` envs (the env owns its batch size; ``make_train`` refuses another).

Everything inside an epoch is ``lax.scan``; the host only runs between epochs. Defaults mirror the
reference DDPG+HER of Andrychowicz et al. (2017) (baselines ``her``).

Devices: ``make_train(env, cfg, mesh)`` runs the same program on a data mesh (sharding.py, docs/sharding.md):
envs, their episodes, the replay episode arrays and each minibatch are split over the devices, everything else
is replicated; ``num_envs`` and ``batch_size`` are global.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
from typing import Any, Callable, Literal, NamedTuple, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mjx_declutter import noisy, replay, sharding, variants
from mjx_declutter.config import check_finite, option
from mjx_declutter.networks import Actor, Critic, Normaliser

Noise = Literal["gaussian", "noisy-independent", "noisy-factorised", "none"]
TargetClip = Literal["auto", "negative", "off"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Learner hyper-parameters; train.py builds the CLI from these fields."""
    epochs: int = option(50, "training epochs; each is n_cycles × (one episode in every env, then n_batches updates)")
    seed: int = option(0, "seed of network init, exploration, env resets and replay sampling")
    num_envs: int = option(64, "parallel environments in all (split over the "
                           "devices); each cycle runs one episode in each")
    n_cycles: int = option(50, "rollout/update cycles per epoch")
    n_batches: int = option(40, "optimisation steps per cycle")
    n_test: int = option(1, "deterministic test rollouts (of num_envs episodes each) at the end of every epoch")
    batch_size: int = option(256, "transitions per optimisation step, in all (split evenly over the devices)")
    buffer_size: int = option(1_000_000, "replay capacity in transitions (whole episodes, a multiple of num_envs)")
    layers: int = option(3, "hidden layers of actor and critic")
    hidden: int = option(256, "units per hidden layer")
    lr_actor: float = option(1e-3, "Adam learning rate of the actor")
    lr_critic: float = option(1e-3, "Adam learning rate of the critic")
    polyak: float = option(0.95, "target ← polyak·target + (1 − polyak)·online, once per cycle (or every target_every)")
    target_every: int = option(0, "target update after every this many "
                               "optimisation steps; 0: once per cycle, at its end")
    gamma: Optional[float] = option(None, "discount; none: 1 − 1/T")
    target_clip: TargetClip = option("auto", "critic target clip: negative=[−1/(1−γ), "
                                     "0], off, auto (from the env's rewards)")
    action_l2: float = option(1.0, "weight of the mean (action/max_u)² penalty in the actor loss")
    max_u: float = option(1.0, "actor output scale; the env receives action/max_u in [−1, 1]")
    noise: Noise = option("gaussian", "exploration: Gaussian+random actions, "
                          "NoisyNet layers (independent/factorised), none")
    noisy_critic: bool = option(False, "also use NoisyNet layers in the critic (noisy-* only)")
    noise_eps: float = option(0.2, "std of Gaussian action noise, times max_u (gaussian only)")
    random_eps: float = option(0.3, "probability of a uniformly random action (gaussian only)")
    her: replay.Strategy = option("future", "HER goal relabelling strategy")
    replay_k: int = option(4, "relabelled : original goals; a fraction 1 − 1/(1+k) is relabelled")
    norm_eps: float = option(0.01, "minimum std of the obs/goal normaliser")
    norm_clip: float = option(5.0, "normalised inputs are clipped to ±norm_clip")
    clip_obs: float = option(200.0, "raw obs and goals are clipped to ±clip_obs before normalising")
    bc_weight: float = option(0.0, "> 0: the actor also clones the stored demonstrations "
                              "(--demo-episodes) where the critic rates the demo action above its "
                              "own, bc_weight × |π(s) − a_demo|² (Q-filter, Nair et al. 2018); 0: off")
    bc_q_filter: bool = option(True, "clone only where Q(s, a_demo) > Q(s, "
                               "π(s)); off: every demo transition (plain BC)")
    demo_fraction: float = option(0.0, "> 0: this share of every minibatch is drawn from the stored "
                                  "demo episodes (Nair et al. 2018's second buffer, here a second "
                                  "draw from the one buffer); 0: demos are drawn like any episode")
    demo_envs: int = option(0, "> 0: this many envs of every training rollout play the scripted "
                            "demonstration (the sweep, rollout.sweep_policy) instead of the learner, "
                            "inside the compiled epoch; stored as demos, kept out of train/ stats")
    dagger: bool = option(False, "with --bc-weight: the scripted demonstration also labels every state "
                          "the learner visits (its action is stored with each transition) and the cloning "
                          "term follows the labels on all transitions, the learner's own included "
                          "(DAgger, Ross et al. 2011); off: only the demo transitions are cloned")

    @property
    def flags_demos(self) -> bool:
        """Whether stored transitions carry info['demo'] (1: a demonstration), which cloning and demo_fraction read."""
        return self.bc_weight > 0 or self.demo_fraction > 0 or self.demo_envs > 0

    @property
    def plays_demo(self) -> bool:
        """Whether the compiled epoch runs the demonstration policy (make_train's demo_policy)."""
        return self.demo_envs > 0 or self.dagger

    def validate(self) -> "TrainConfig":
        """Raise ValueError with a one-line message for values the learner cannot use."""
        check_finite(self)
        positive = ("epochs", "num_envs", "n_cycles", "n_batches", "n_test", "batch_size", "buffer_size",
                    "layers", "hidden", "lr_actor", "lr_critic", "max_u", "norm_eps", "norm_clip", "clip_obs")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("replay_k", "action_l2", "noise_eps", "seed", "target_every", "bc_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size {self.batch_size} exceeds buffer_size {self.buffer_size} (transitions)")
        if not 0.0 <= self.polyak < 1.0:
            raise ValueError(f"polyak must be in [0, 1), got {self.polyak}")
        if self.gamma is not None and not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if not 0 <= self.demo_envs < self.num_envs:
            raise ValueError(f"demo_envs must be in [0, num_envs={self.num_envs}), got {self.demo_envs}")
        if self.dagger and not self.bc_weight > 0:
            raise ValueError("dagger labels are followed by the cloning term: it needs bc_weight > 0")
        if not 0.0 <= self.demo_fraction < 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1), got {self.demo_fraction}")
        if not 0.0 <= self.random_eps <= 1.0:
            raise ValueError(f"random_eps must be in [0, 1], got {self.random_eps}")
        if self.noisy_critic and not self.noise.startswith("noisy-"):
            raise ValueError("noisy_critic needs --noise noisy-independent or noisy-factorised")
        return self


@flax.struct.dataclass
class TrainingState:
    actor_params: Any
    critic_params: Any
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    obs_norm: Normaliser
    goal_norm: Normaliser
    replay: replay.ReplayState
    key: jax.Array        # env resets, exploration and evaluation
    noise_key: jax.Array  # NoisyNet ε: advanced after every optimisation step, fixed while acting (§6.2.3)
    env_steps: jax.Array
    updates: jax.Array
    epoch: jax.Array


@flax.struct.dataclass
class PolicyState:
    """What the learner's policy acts from (``Policy.act``): the part of a TrainingState that train.py also
    saves on its own, in logdir/policy, small enough to copy off the machine that trained it."""
    actor_params: Any
    obs_norm: Normaliser
    goal_norm: Normaliser

    @classmethod
    def of(cls, ts) -> "PolicyState":
        return cls(actor_params=ts.actor_params, obs_norm=ts.obs_norm, goal_norm=ts.goal_norm)


NOISE_KINDS = {"noisy-independent": "independent", "noisy-factorised": "factorised"}  # TrainConfig.noise -> noisy


class Networks(NamedTuple):
    """Actor and critic of a TrainConfig, with the all-zero NoisyNet ε of each (empty without NoisyNet)."""
    actor: Actor
    critic: Critic
    actor_noise0: Any
    critic_noise0: Any
    noise_kind: Optional[str]  # "independent" | "factorised" | None (Gaussian or no exploration)
    critic_kind: Optional[str]  # the critic's noise kind: noise_kind with --noisy-critic, else None

    def pi(self, params, noise, og):
        return self.actor.apply({"params": params, "noise": noise}, og)

    def q(self, params, noise, og, u):
        return self.critic.apply({"params": params, "noise": noise}, og, u)


def make_networks(env, cfg: TrainConfig) -> Networks:
    noise_kind = NOISE_KINDS.get(cfg.noise)
    critic_kind = noise_kind if cfg.noisy_critic else None
    hidden = (cfg.hidden,) * cfg.layers
    actor = Actor(env.action_size, hidden, cfg.max_u, noise_kind)
    critic = Critic(hidden, cfg.max_u, critic_kind)
    og0, u0 = jnp.zeros((env.obs_size + env.goal_size,)), jnp.zeros((env.action_size,))
    actor_noise0 = noisy.zeros(jax.eval_shape(actor.init, jax.random.PRNGKey(0), og0).get("noise", {}))
    critic_noise0 = noisy.zeros(jax.eval_shape(critic.init, jax.random.PRNGKey(0), og0, u0).get("noise", {}))
    return Networks(actor, critic, actor_noise0, critic_noise0, noise_kind, critic_kind)


Act = Callable[[Any, jax.Array], jax.Array]  # act(states, key) -> (n, action_size) env actions in [-1, 1]


class Policy(NamedTuple):
    """The learner's behaviour policy (``make_policy``), the one that training rollouts, the perception loop,
    play and the evaluations act with.

    ``act(ps, obs, noise, key, explore)`` -> (n, action_size) in [-max_u, max_u] for batched goal-env
    observations; ``ps`` is a PolicyState or a TrainingState. ``explore`` may be traced, so that training and
    test rollouts share one compiled rollout; ``noise`` holds one NoisyNet ε per env (``new_noise``).
    """
    act: Callable
    new_noise: Callable  # new_noise(key, n) -> per-env NoisyNet ε, held fixed over an episode; None without NoisyNet
    normalise: Callable  # normalise(ps, obs, goal) -> the networks' input: clipped, normalised obs ‖ goal
    max_u: float

    def mean(self, ps) -> Act:
        """The mean policy of ``ps`` (no exploration) as env actions in [-1, 1]: what play and the evaluations run.
        A ``jax.tree_util.Partial`` holding the PolicyState as its leaves, so that a compiled rollout takes the
        parameters as an argument (rollout.rollout): every checkpoint of one architecture shares its compile, also
        through JAX's persistent cache, and no parameter is folded into the program as a constant."""
        return jax.tree_util.Partial(self._mean, PolicyState.of(ps))

    def _mean(self, ps, states, key):
        n = states.obs["observation"].shape[0]
        return self.act(ps, states.obs, self.new_noise(key, n), key, False) / self.max_u


def make_policy(env, cfg: TrainConfig, nets: Optional[Networks] = None, cfgs: Sequence[TrainConfig] = ()) -> Policy:
    """The behaviour policy of a TrainConfig: Gaussian + uniformly random actions (the HER reference), or NoisyNet
    layers whose ε is held fixed per env and episode (thesis §6.2.3); ``explore=False`` is the mean policy.
    ``cfgs``: the configs of a many-run program's runs, where they differ in the noise scales (variants.py)."""
    nets = make_networks(env, cfg) if nets is None else nets
    kind = nets.noise_kind
    cfgs = tuple(cfgs) or (cfg,)

    def normalise(ps, o, g):
        o = ps.obs_norm.normalise(jnp.clip(o, -cfg.clip_obs, cfg.clip_obs), cfg.norm_eps, cfg.norm_clip)
        g = ps.goal_norm.normalise(jnp.clip(g, -cfg.clip_obs, cfg.clip_obs), cfg.norm_eps, cfg.norm_clip)
        return jnp.concatenate([o, g], axis=-1)

    def act(ps, obs, noise, key, explore):
        og = normalise(ps, obs["observation"], obs["desired_goal"])
        if kind:  # ε = 0 (the mean network) when testing
            noise = jax.tree.map(lambda e: jnp.where(explore, e, 0.0), noise)
            return jax.vmap(nets.pi, in_axes=(None, 0, 0))(ps.actor_params, noise, og)
        u = nets.pi(ps.actor_params, nets.actor_noise0, og)
        if cfg.noise == "gaussian":
            k_n, k_r, k_p = jax.random.split(key, 3)
            noise_eps, random_eps = (variants.per_run(cfgs, lambda c, f=f: getattr(c, f))
                                     for f in ("noise_eps", "random_eps"))
            noisy_u = jnp.clip(u + noise_eps * cfg.max_u * jax.random.normal(k_n, u.shape),
                               -cfg.max_u, cfg.max_u)
            rand = jax.random.uniform(k_r, u.shape, minval=-cfg.max_u, maxval=cfg.max_u)
            noisy_u = jnp.where(jax.random.bernoulli(k_p, random_eps, (u.shape[0], 1)), rand, noisy_u)
            u = jnp.where(explore, noisy_u, u)
        return u

    def new_noise(key, n):
        if not kind:
            return None
        return jax.vmap(lambda k: noisy.resample(nets.actor_noise0, k, kind))(jax.random.split(key, n))

    return Policy(act, new_noise, normalise, cfg.max_u)


def _wmean(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1.0)


def make_losses(pi: Callable, q: Callable, gamma: float, clip_range: tuple[float, float],
                action_l2: float, max_u: float, bc_weight: float = 0.0, bc_q_filter: bool = True,
                dagger: bool = False):
    """DDPG losses (Lillicrap et al. 2016, eqs. 4–6; thesis Algorithm 1, steps 5–7) over weighted batches.

    ``pi(params, noise, og)`` and ``q(params, noise, og, u)`` apply the networks; a batch holds ``og``,
    ``og2`` (normalised obs ‖ goal at t and t+1), ``u``, ``r`` and the weights ``w``; ``noise`` holds the
    ε of each network for this update. With ``bc_weight`` > 0 the batch also holds ``demo`` (1 for a transition
    of a stored demonstration) and ``label`` (the demonstration's action: the stored action, or with DAgger
    labels the demonstration policy's action at that state), and the actor loss adds Nair et al.'s (2018)
    Q-filtered cloning term: bc_weight × the mean, over the demo transitions where Q(s, a_demo) > Q(s, π(s)),
    of |π(s) − a_demo|². ``bc_q_filter=False`` drops the filter: the mean runs over every demo transition.
    ``dagger`` clones the labels of every transition, not only the demo ones.
    """
    def critic_loss(critic_params, target_actor_params, target_critic_params, batch, noise):
        u2 = pi(target_actor_params, noise["target_actor"], batch["og2"])
        y = batch["r"] + gamma * q(target_critic_params, noise["target_critic"], batch["og2"], u2)
        y = jax.lax.stop_gradient(jnp.clip(y, *clip_range))  # y = r + γ Q'(s', π'(s')), clipped (HER §4)
        q_sa = q(critic_params, noise["critic"], batch["og"], batch["u"])
        loss = _wmean((y - q_sa) ** 2, batch["w"])
        return loss, {"q_mean": _wmean(q_sa, batch["w"]), "target_mean": _wmean(y, batch["w"])}

    def actor_loss(actor_params, critic_params, batch, noise):
        u = pi(actor_params, noise["actor"], batch["og"])
        q_pi = q(critic_params, noise["critic"], batch["og"], u)
        penalty = jnp.mean((u / max_u) ** 2, axis=-1)  # action L2 penalty of the HER reference
        loss = -_wmean(q_pi, batch["w"]) + action_l2 * _wmean(penalty, batch["w"])
        if not bc_weight:
            return loss, {}
        label = batch.get("label", batch["u"])
        q_demo = q(critic_params, noise["critic"], batch["og"], label)
        better = (q_demo > q_pi) if bc_q_filter else jnp.ones_like(q_pi, bool)
        cloned = batch["w"] if dagger else batch["w"] * batch["demo"]  # the transitions with a demo action
        keep = jax.lax.stop_gradient(cloned * better)  # the Q-filter
        bc = _wmean(jnp.sum((u - label) ** 2, axis=-1), keep)
        return loss + bc_weight * bc, {"bc_loss": bc, "bc_share": jnp.sum(keep) / jnp.maximum(jnp.sum(cloned), 1.0)}

    return critic_loss, actor_loss


def target_clip_range(cfg: TrainConfig, env, gamma: float) -> tuple[float, float]:
    """The critic-target clip: [−1/(1−γ), 0] for −1/0 rewards, none for decluttering's positive rewards."""
    mode = cfg.target_clip
    if mode == "auto":
        rng = getattr(env, "reward_range", None)
        if rng is not None:
            lo, hi = rng
            return min(lo, 0.0) / (1.0 - gamma), max(hi, 0.0) / (1.0 - gamma)
        task = getattr(getattr(env, "cfg", None), "task", None)
        mode = "negative" if task in ("reach", "push") else "off"
    if mode == "negative":
        return -1.0 / (1.0 - gamma), 0.0
    return -jnp.inf, jnp.inf


def _tree_mean_finite(tree: Any, w: jax.Array | float = 1.0) -> Any:
    """Mean of the finite entries of every leaf, each entry weighted by ``w`` (broadcast against the leaf)."""
    def mean(x):
        ok = jnp.isfinite(x) * w
        return jnp.sum(jnp.where(ok > 0, x, 0.0) * ok) / jnp.maximum(ok.sum(), 1)
    return jax.tree.map(mean, tree)


def her_values(cfgs: Sequence[TrainConfig]):
    """(strategy, replay_k) of the run being traced: names and numbers, or traced where the runs differ."""
    return (variants.per_run(cfgs, lambda c: c.her, replay.STRATEGIES.index),
            variants.per_run(cfgs, lambda c: c.replay_k))


def store_episodes(ts: TrainingState, episodes, blowup, key, cfg: TrainConfig, layout,
                   cfgs: Sequence[TrainConfig] = ()) -> TrainingState:
    """Insert episodes into the replay buffer (in ``layout``) and update the normalisers with their valid
    transitions, goals HER-relabelled as at sample time. ``env_steps`` is the caller's to count. ``cfgs``: the
    configs of a many-run program's runs, where they differ in the HER strategy or replay_k (variants.py)."""
    n_envs, horizon = blowup.shape[0], episodes.obs.shape[1] - 1
    valid = replay.episode_valid(episodes, blowup)
    clean = replay.sanitise(episodes)
    mask = jnp.broadcast_to(valid[:, None], (n_envs, horizon))
    goals = replay.relabel_all(key, clean, valid, *her_values(tuple(cfgs) or (cfg,)))
    clip = lambda x: jnp.clip(x, -cfg.clip_obs, cfg.clip_obs)
    return ts.replace(replay=replay.insert(ts.replay, episodes, blowup, layout),
                      obs_norm=ts.obs_norm.update(clip(clean.obs[:, :horizon]), mask),
                      goal_norm=ts.goal_norm.update(clip(goals), mask))


def stored_info(env, cfg: TrainConfig, info: dict, demo=False, label=None) -> dict:
    """What a stored transition keeps of the env's info: the part that compute_reward reads
    (env.reward_info_keys), for HER, with the demo flag (``demo``: per env, broadcast over the leading axes) and,
    with DAgger labels, the demonstration's action ``label``. The compiled epoch and the perception loop both
    store through this, so their episodes share one tree."""
    keys = getattr(env, "reward_info_keys", None)
    out = dict(info) if keys is None else {k: info[k] for k in keys}
    if cfg.flags_demos:
        out["demo"] = jnp.broadcast_to(jnp.asarray(demo, jnp.float32), jnp.shape(info["blowup"]))
    if cfg.dagger:
        out["label"] = label
    return out


class Trainer(NamedTuple):
    init: Callable[[jax.Array], TrainingState]
    epoch: Callable[[TrainingState], tuple[TrainingState, dict]]
    # the same epoch in calls of k cycles, for a host that checks for signals between them (runner.py):
    # chunk(ts, start, k) -> (ts, outputs) for cycles start..start+k−1; finish(ts, [outputs]) -> (ts, metrics)
    chunk: Callable[[TrainingState, int, int], tuple[TrainingState, Any]]
    finish: Callable[[TrainingState, list], tuple[TrainingState, dict]]
    cycles: int  # per epoch: n_cycles + n_test
    evaluate: Callable[[TrainingState], dict]
    update: Callable[[TrainingState], tuple[TrainingState, dict]]  # one optimisation step, not jitted
    trace_counts: collections.Counter  # Python-side traces per function, for tests
    capacity: int  # replay capacity in episodes
    mesh: jax.sharding.Mesh  # the data mesh the state lives on
    layout: replay.Layout  # where each device's episodes sit in the replay arrays
    relayout: Callable[[TrainingState, int], TrainingState]  # (ts, shards it was saved with) -> ts in `layout`
    reset: Callable[[jax.Array], Any]  # key -> num_envs fresh env states, split over the devices as in rollouts
    policy: Policy  # the behaviour policy the epoch acts with; everything else that acts uses it too
    runs: int = 1  # independent learners in the program; > 1: a leading run axis on the state and the metrics


def check_env(env, cfg: TrainConfig, demo_policy: Optional[Callable]) -> None:
    """One-line ValueErrors for an env or demonstration policy that this learner cannot train with."""
    built = getattr(env, "num_envs", cfg.num_envs)
    if built != cfg.num_envs:
        raise ValueError(f"the env was built for num_envs {built} but the learner steps --num-envs {cfg.num_envs}: "
                         f"build it with make_env(cfg, num_envs={cfg.num_envs})")
    if cfg.plays_demo and demo_policy is None:
        raise ValueError(f"{'dagger' if cfg.dagger else f'demo_envs {cfg.demo_envs}'} needs a demonstration policy "
                         "(make_train's demo_policy)")


def make_train(env, cfg: TrainConfig, mesh: Optional[jax.sharding.Mesh] = None,
               demo_policy: Optional[Callable] = None, runs: int = 1, measure: Optional[Callable] = None,
               run_cfgs: Sequence[TrainConfig] = ()) -> Trainer:
    """Build the compiled DDPG+HER learner for ``env`` (a GoalEnv built for ``cfg.num_envs`` envs) on ``mesh``
    (default: all devices). ``demo_policy(states, key) -> actions in [-1, 1]`` (batched, jittable; rollout.py's
    policies) is what the first ``cfg.demo_envs`` envs of every training rollout play, and with ``cfg.dagger``
    it labels every state of the training rollouts.

    ``runs`` > 1 trains that many independent learners in one program (PureJaxRL's vmapped seeds): every leaf of
    the state and of the metrics gains a leading run axis, ``init`` takes ``init_keys(seed, runs)``, and run i
    behaves as a one-run learner initialised with ``init_keys(seed + i)``. Each run steps its own ``num_envs``
    envs; ``reset``, ``update`` and ``policy`` stay those of one run (slice the state: ``run_state``).

    ``measure(states) -> (count, stats)`` (perception.make_device_measure: render, HED and contour count inside
    the program) measures every episode of every cycle after its reset and after its last step and writes the
    count into the env state (env.set_contours), so that every stored transition carries measured counts; the
    rollout stats then add the counts' and visible objects' start, end and gain (``revealed``).

    ``run_cfgs`` (one per run; default: ``cfg`` for every run) lets the runs differ in the values of
    variants.TRAIN_FIELDS (the HER strategy, the noise scales, ...): run i then behaves as a one-run learner of
    ``run_cfgs[i]``. The env's runs may differ in its reward likewise (env.make_env's ``run_cfgs``)."""
    cfg.validate()
    if not (isinstance(runs, int) and runs >= 1):
        raise ValueError(f"runs must be an int >= 1, got {runs!r}")
    cfgs = tuple(run_cfgs) or (cfg,)
    if len(cfgs) not in (1, runs):
        raise ValueError(f"run_cfgs holds {len(cfgs)} configs for {runs} runs")
    variants.check(cfgs)
    if runs > 1 and getattr(env, "impl", "jax") == "warp":  # its contact buffers hold one run's envs
        raise ValueError(f"--seeds {runs} runs under --impl jax: MuJoCo Warp's buffers are sized for one run's envs")
    check_env(env, cfg, demo_policy)
    mesh = sharding.make_mesh() if mesh is None else mesh
    sharding.check_divisible(cfg.num_envs, cfg.batch_size, mesh.size)
    horizon, n_envs = env.episode_length, cfg.num_envs
    capacity = max(cfg.buffer_size // horizon // n_envs, 1) * n_envs
    nets = make_networks(env, cfg)
    policy = make_policy(env, cfg, nets, cfgs)
    trace_counts = collections.Counter()
    layout = replay.Layout(mesh.size, n_envs)
    split = lambda tree: sharding.constrain(tree, mesh)  # axis 0 over the devices
    rollout = _make_rollout(env, cfg, policy, demo_policy, split, measure)
    learn, sgd_step = _make_learn(env, cfg, nets, policy, layout, split, cfgs)

    cycles, finish, total = _make_cycles(cfg, rollout, learn, n_envs)

    def epoch(ts):
        trace_counts["epoch"] += 1
        return finish(*cycles(ts, 0, total))

    def chunk(ts, start, k: int):
        trace_counts["chunk"] += 1
        return cycles(ts, start, k)

    def evaluate(ts):
        """Deterministic test rollouts of the current policy, outside an epoch (the epoch reports its own)."""
        trace_counts["evaluate"] += 1
        _, _, stats = rollout(ts, jax.random.fold_in(ts.key, 0x7E57), n_envs, jnp.array(False))
        return stats

    init = _make_init(env, cfg, nets, capacity, trace_counts)
    fns = {"init": init, "epoch": epoch, "chunk": chunk, "finish": finish, "evaluate": evaluate}
    if runs > 1:  # the same functions over a leading run axis of the state, the keys and the outputs
        fns = {name: variants.run_vmap(f) for name, f in fns.items() if name != "chunk"}
        fns["chunk"] = functools.partial(_chunk_runs, chunk)
    state_sh = sharding.state_shardings(jax.eval_shape(fns["init"], init_keys(0, runs)), mesh,
                                        lambda ts: ts.replay.episodes, axis=int(runs > 1))
    rep = sharding.replicated(mesh)

    def relayout(ts, saved_shards):
        """A restored state from a run on ``saved_shards`` devices, with its replay arrays in this layout."""
        src = replay.Layout(saved_shards, n_envs)
        if src == layout:
            return ts
        move_one = lambda ts: ts.replace(replay=replay.relayout(ts.replay, src, layout))
        move = jax.jit(move_one if runs == 1 else variants.run_vmap(move_one), out_shardings=state_sh,
                       donate_argnums=0)
        return move(ts)

    return Trainer(init=jax.jit(fns["init"], out_shardings=state_sh),
                   epoch=jax.jit(fns["epoch"], donate_argnums=0, out_shardings=(state_sh, rep)),
                   chunk=jax.jit(fns["chunk"], static_argnums=2, donate_argnums=0, out_shardings=(state_sh, rep)),
                   finish=jax.jit(fns["finish"], donate_argnums=0, out_shardings=(state_sh, rep)), cycles=total,
                   evaluate=jax.jit(fns["evaluate"], out_shardings=rep),
                   update=sgd_step, trace_counts=trace_counts, capacity=capacity,
                   mesh=mesh, layout=layout, relayout=relayout,
                   reset=jax.jit(lambda key: _reset_envs(env, split, key, n_envs)), policy=policy, runs=runs)


def init_keys(seed: int, runs: int = 1, values: int = 1) -> jax.Array:
    """``Trainer.init``'s key: that of seed ``seed`` for one run, else the stacked keys of seeds seed..seed+runs−1,
    repeated for each of ``values`` (a --vary program's runs: its values' seeds, value by value)."""
    if runs * values == 1:
        return jax.random.PRNGKey(seed)
    return jnp.stack([jax.random.PRNGKey(seed + i) for _ in range(values) for i in range(runs)])


def run_state(ts, i: int):
    """Run i of a many-run state (``make_train(…, runs=K)``): a one-run TrainingState."""
    return jax.tree.map(lambda x: x[i], ts)


def stack_runs(states: list):
    """The many-run state of one-run states (``run_state``'s inverse)."""
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def _chunk_runs(chunk, ts, start, k: int):
    """``chunk`` over a leading run axis (the cycle index and count are shared)."""
    return variants.run_vmap(lambda t: chunk(t, start, k))(ts)


def _make_cycles(cfg: TrainConfig, rollout, learn, n_envs: int):
    """(cycles, finish, total): ``cycles(ts, start, k)`` runs cycles start..start+k−1 of an epoch as one scan and
    ``finish(ts, outs)`` makes the epoch's metrics from all its cycles' outputs; an epoch has ``total`` cycles."""
    def cycle(ts, i):
        """Cycles 0..n_cycles−1 explore and learn; the n_test cycles after them are test rollouts.

        Sharing one rollout call site keeps a single copy of env.step in the compiled epoch, which
        halves its compile time on CPU.
        """
        testing = i >= cfg.n_cycles
        key, k_roll, k_her = jax.random.split(ts.key, 3)
        episodes, blowup, stats = rollout(ts, k_roll, n_envs, ~testing)
        ts = ts.replace(key=key)
        no_losses = jax.eval_shape(learn, ts, episodes, blowup, k_her)[1]
        ts, losses = jax.lax.cond(
            testing, lambda ts: (ts, _zeros(no_losses)),
            lambda ts: learn(ts, episodes, blowup, k_her), ts)
        return ts, (stats, losses)

    total = cfg.n_cycles + cfg.n_test

    def cycles(ts, start, k: int):
        """Cycles start..start+k−1 of an epoch (k divides the epoch's cycles: chunk_size), as one scan."""
        return jax.lax.scan(cycle, ts, start + jnp.arange(k))

    def finish(ts, outs):
        """The epoch's metrics from its cycles' outputs (one chunk's, or a list of chunks' in order)."""
        outs = [outs] if isinstance(outs, tuple) else outs
        stats, losses = jax.tree.map(lambda *x: jnp.concatenate(x), *outs)
        train = {**{f"train/{k}": v for k, v in stats.items()}, **losses}
        train = jax.tree.map(lambda x: jnp.mean(x[:cfg.n_cycles]), train)
        test = jax.tree.map(lambda x: jnp.mean(x[cfg.n_cycles:]),  # success_rate, return, … of the tests
                            {k: v for k, v in stats.items() if k != "demo_return"})
        return ts.replace(epoch=ts.epoch + 1), {**train, **test}

    return cycles, finish, total


def chunk_size(cycles: int, per_call: int) -> int:
    """The cycles of each of an epoch's compiled calls: the largest divisor of its ``cycles`` up to ``per_call``
    (a remainder would need a second program, and padding the last call with a ``lax.cond`` that skips cycles
    made a CPU epoch 150 times slower)."""
    return max(d for d in range(1, min(per_call, cycles) + 1) if cycles % d == 0)


def _zeros(shapes):
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def _reset_envs(env, split, key, n):
    """n fresh env states, each device holding the envs it steps."""
    return split(jax.vmap(env.reset)(split(jax.random.split(key, n))))


def _make_rollout(env, cfg: TrainConfig, policy: Policy, demo_policy, split, measure=None):
    """rollout(ts, key, n, explore) -> (Episodes, blowup (n, T), stats): one episode in each of n envs, the
    first cfg.demo_envs of them (when exploring) playing ``demo_policy``. With ``measure`` every episode is
    measured after its reset and after its last step, and the count goes into the env state (set_contours)."""
    horizon = env.episode_length
    reward_info = functools.partial(stored_info, env, cfg)

    def measured(states):
        count, stats = measure(states)
        return split(jax.vmap(env.set_contours)(states, count)), stats

    def rollout(ts, key, n, explore):
        k_reset, k_steps = jax.random.split(key)
        states = _reset_envs(env, split, k_reset, n)
        if measure is not None:
            states, start = measured(states)
        noise = policy.new_noise(jax.random.fold_in(ts.noise_key, 1), n)  # one ε per env for the episode (§6.2.3)
        noise = None if noise is None else split(noise)
        demo = (jnp.arange(n) < cfg.demo_envs) & explore  # (n,): envs that play the demonstration

        def step(states, xs):
            k, t = xs
            u = policy.act(ts, states.obs, noise, k, explore)
            label = cfg.max_u * demo_policy(states, k) if cfg.plays_demo else None  # the demo's action here
            if cfg.demo_envs:
                u = jnp.where(demo[:, None], label, u)
            u = split(u)
            nxt = split(jax.vmap(env.step)(states, u / cfg.max_u))
            end = None
            if measure is not None:  # after the last step only: one branch, so the render runs once an episode
                nxt, end = jax.lax.cond(t == horizon - 1, measured,
                                        lambda s: (s, jax.tree.map(jnp.zeros_like, start)), nxt)
            return nxt, (states.obs, u, label, nxt.info, nxt.reward, nxt.metrics, end)

        final, (obs, u, label, info, reward, metrics, end) = jax.lax.scan(
            step, states, (jax.random.split(k_steps, horizon), jnp.arange(horizon)))
        bt = lambda x: jnp.swapaxes(x, 0, 1)  # (T, n, …) -> (n, T, …)
        with_final = lambda seq, last: jnp.concatenate([bt(seq), last[:, None]], axis=1)
        episodes = split(replay.Episodes(
            obs=with_final(obs["observation"], final.obs["observation"]),
            ag=with_final(obs["achieved_goal"], final.obs["achieved_goal"]),
            g=bt(obs["desired_goal"]), u=bt(u), info=jax.tree.map(bt, reward_info(info, demo, label))))
        blowup = split(bt(info["blowup"]) if "blowup" in info else jnp.zeros((n, horizon), bool))
        stats = _rollout_stats(env, cfg, episodes, blowup, final, reward, metrics, demo)
        if measure is not None:
            stats.update(_measured_stats(env, cfg, episodes, blowup, demo, start,
                                         jax.tree.map(lambda x: x[-1], end)))
        return episodes, blowup, stats

    return rollout


def _measured_stats(env, cfg: TrainConfig, episodes, blowup, demo, start: dict, end: dict) -> dict:
    """What a measured rollout adds, over the learner's valid episodes: the return as the stored transitions
    pay it (compute_reward with the measured counts), and the counts' and visible objects' start, end and gain."""
    w = replay.episode_valid(episodes, blowup).astype(jnp.float32) * (1.0 - demo.astype(jnp.float32))
    r = env.compute_reward(episodes.ag[:, 1:], episodes.g, episodes.info)
    out = {"measured_return": _wmean(r.sum(1), w)}
    for name in start:  # contours, visible, and a depth count source's count
        s, e = (jnp.asarray(x[name], jnp.float32) for x in (start, end))
        out.update({f"{name}_start": _wmean(s, w), f"{name}_end": _wmean(e, w)})
        gain = {"contours": "contour_gain", "visible": "revealed"}.get(name, f"{name}_gain")
        out[gain] = out[f"{name}_end"] - out[f"{name}_start"]
    return out


def _rollout_stats(env, cfg: TrainConfig, episodes, blowup, final, reward, metrics, demo) -> dict:
    """The learner's success rate, return, blow-up rate and env metrics over a rollout's valid episodes."""
    valid = replay.episode_valid(episodes, blowup).astype(jnp.float32)
    learner = 1.0 - demo.astype(jnp.float32)  # the stats are the learner's
    returns = jnp.where(valid > 0, reward.sum(0), 0.0)
    success = env.is_success(final.obs["achieved_goal"], final.obs["desired_goal"])
    stats = {"success_rate": _wmean(jnp.asarray(success, jnp.float32), valid * learner),
             "return": _wmean(returns, valid * learner),
             "blowup_rate": 1.0 - _wmean(valid, learner)}
    if cfg.demo_envs:
        stats["demo_return"] = _wmean(returns, valid * (1.0 - learner))
    stats.update({f"env/{k}": v for k, v in _tree_mean_finite(metrics, learner).items()})
    return stats


def _make_learn(env, cfg: TrainConfig, nets: Networks, policy: Policy, layout, split,
                cfgs: Sequence[TrainConfig] = ()):
    """(learn, sgd_step): learn(ts, episodes, blowup, key) stores one rollout, then makes n_batches updates and
    the target updates of the HER reference's cycle; sgd_step(ts) is one critic + actor update. ``cfgs``: the
    runs' configs (make_train's run_cfgs), read in the traced run."""
    horizon = env.episode_length
    cfgs = tuple(cfgs) or (cfg,)
    gamma = cfg.gamma if cfg.gamma is not None else 1.0 - 1.0 / horizon
    losses = lambda: make_losses(nets.pi, nets.q, gamma, target_clip_range(cfg, env, gamma),
                                 variants.per_run(cfgs, lambda c: c.action_l2), cfg.max_u, cfg.bc_weight,
                                 cfg.bc_q_filter, cfg.dagger)  # at trace time: action_l2 may be the run's
    actor_opt, critic_opt = optax.adam(cfg.lr_actor), optax.adam(cfg.lr_critic)

    def update_noise(key):
        draw = lambda noise0, k, kind: noisy.resample(noise0, k, kind) if kind else noise0
        k = jax.random.split(key, 4)
        return {"actor": draw(nets.actor_noise0, k[0], nets.noise_kind),
                "target_actor": draw(nets.actor_noise0, k[1], nets.noise_kind),
                "critic": draw(nets.critic_noise0, k[2], nets.critic_kind),
                "target_critic": draw(nets.critic_noise0, k[3], nets.critic_kind)}

    def sgd_step(ts):
        critic_loss, actor_loss = losses()
        buf, tr = replay.sample(ts.replay, cfg.batch_size, *her_values(cfgs), env.compute_reward, layout,
                                cfg.demo_fraction)
        tr = split(tr)  # data parallel: each device takes batch_size / D rows; the loss means sum over devices
        batch = {"og": policy.normalise(ts, tr.o, tr.g), "og2": policy.normalise(ts, tr.o2, tr.g), "u": tr.u,
                 "r": tr.r, "w": tr.w, "demo": tr.demo, "label": tr.label}
        noise_key, k = jax.random.split(ts.noise_key)
        noise = update_noise(k)
        (c_loss, aux), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(
            ts.critic_params, ts.target_actor_params, ts.target_critic_params, batch, noise)
        (a_loss, a_aux), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(
            ts.actor_params, ts.critic_params, batch, noise)
        c_upd, c_opt_state = critic_opt.update(c_grad, ts.critic_opt_state)
        a_upd, a_opt_state = actor_opt.update(a_grad, ts.actor_opt_state)
        ts = ts.replace(critic_params=optax.apply_updates(ts.critic_params, c_upd),
                        actor_params=optax.apply_updates(ts.actor_params, a_upd),
                        critic_opt_state=c_opt_state, actor_opt_state=a_opt_state,
                        replay=buf, noise_key=noise_key, updates=ts.updates + 1)
        return ts, {"critic_loss": c_loss, "actor_loss": a_loss, **aux, **a_aux}

    def update_targets(ts):
        polyak = lambda target, online: jax.tree.map(lambda t, p: cfg.polyak * t + (1.0 - cfg.polyak) * p,
                                                     target, online)
        return ts.replace(target_actor_params=polyak(ts.target_actor_params, ts.actor_params),
                          target_critic_params=polyak(ts.target_critic_params, ts.critic_params))

    def update_step(ts, i):
        ts, losses = sgd_step(ts)
        if cfg.target_every:  # the reference's target cadence (every 40 updates) with longer cycles
            ts = jax.lax.cond((i + 1) % cfg.target_every == 0, update_targets, lambda ts: ts, ts)
        return ts, losses

    def learn(ts, episodes, blowup, key):
        ts = store_episodes(ts, episodes, blowup, key, cfg, layout, cfgs)
        ts = ts.replace(env_steps=ts.env_steps + cfg.num_envs * horizon)
        ts, losses = jax.lax.scan(update_step, ts, jnp.arange(cfg.n_batches))
        if not cfg.target_every:
            ts = update_targets(ts)
        return ts, jax.tree.map(jnp.mean, losses)

    return learn, sgd_step


def _make_init(env, cfg: TrainConfig, nets: Networks, capacity: int, trace_counts):
    """init(key) -> a fresh TrainingState: networks, Adam states, normalisers and an empty replay buffer."""
    horizon = env.episode_length
    og0, u0 = jnp.zeros((env.obs_size + env.goal_size,)), jnp.zeros((env.action_size,))
    actor_opt, critic_opt = optax.adam(cfg.lr_actor), optax.adam(cfg.lr_critic)
    # The info pytree an env step stores, traced once here (init itself is traced twice: shardings, then jit). An
    # env whose runs pay different rewards reads its run's under the run axis (variants.per_run): one of size 1.
    step = lambda k: env.step(env.reset(k), u0)
    if getattr(env, "run_cfgs", ()):
        step_shape = jax.eval_shape(variants.run_vmap(step), jnp.zeros((1, 2), jnp.uint32))
        step_info = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), step_shape.info)
    else:
        step_info = jax.eval_shape(step, jax.random.PRNGKey(0)).info
    info = stored_info(env, cfg, step_info, label=u0)

    def init(key):
        trace_counts["init"] += 1
        k_a, k_c, k_buf, k_noise, k_run = jax.random.split(key, 5)
        a_params = nets.actor.init(k_a, og0)["params"]
        c_params = nets.critic.init(k_c, og0, u0)["params"]
        example = replay.Episodes(
            obs=jax.ShapeDtypeStruct((1, horizon + 1, env.obs_size), jnp.float32),
            ag=jax.ShapeDtypeStruct((1, horizon + 1, env.goal_size), jnp.float32),
            g=jax.ShapeDtypeStruct((1, horizon, env.goal_size), jnp.float32),
            u=jax.ShapeDtypeStruct((1, horizon, env.action_size), jnp.float32),
            info=jax.tree.map(lambda x: jax.ShapeDtypeStruct((1, horizon, *x.shape), x.dtype), info))
        return TrainingState(
            actor_params=a_params, critic_params=c_params,
            target_actor_params=a_params, target_critic_params=c_params,
            actor_opt_state=actor_opt.init(a_params), critic_opt_state=critic_opt.init(c_params),
            obs_norm=Normaliser.create(env.obs_size), goal_norm=Normaliser.create(env.goal_size),
            replay=replay.init(capacity, example, k_buf), key=k_run, noise_key=k_noise,
            env_steps=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32),
            epoch=jnp.zeros((), jnp.int32))

    return init
