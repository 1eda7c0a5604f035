"""Prediction quality of the rotation world model on DMControl data, against no change, an affine map and an MLP.

What it measures, per task (walker-walk d = 24, humanoid-walk d = 67, dog-run d = 223) and data regime:

* ``random``: 8 fixed random primitives (uniform in [-1, 1]^A, seeded), one drawn uniformly at every step;
* ``held``: the same primitives, each held for runs of 5 to 20 steps;
* ``agent``: the skill-phase transitions (``"primitive" >= 0``) of a short SILEO run of ``recipes/train.py``
  (its replay buffer, ``<run_dir>/checkpoint/buffer``), labelled by the executed primitive; the run evaluates
  every 1000 agent steps, so its ``skills.csv`` holds the agent's own held-out 1- and 5-step errors
  (``SileoAgent.metrics``: every 10th episode never observed by its rotations), reported next to ours.

Training and held-out transitions are split by episodes (the last ones are held out). Models, each fitted on
the training transitions only:

* ``rotation, defaults``: ``RotationWorldModel(d, K)`` with the library's defaults (float32, running
  normalisation, ``identity_prior=2``: ``B + 2 I``, usable once a skill has ``min_transitions = 2 d``
  transitions), one ``observe`` of the training set and ``solve``; a skill predicts only where its rotation is
  usable (``usable_mask``), the others fall back to no change;
* ``identity_prior=c`` / ``min_transitions=m``: the same model with other explicit settings of the library
  (``identity_prior=0, min_transitions=0`` is the paper's plain Wahba fit, usable once its optimum is unique);
* ``prop lam``: not in the library, the default accumulator's ``B`` solved by ``solve_wahba`` on
  ``B + lam (count / n) I`` (a fraction ``lam`` of pseudo "no change" transitions), ``n = d + 1``;
* ``forgetting`` / ``pool``: ``RotationWorldModel(forgetting=1 - 1/(2d))`` fed in time order (library defaults
  otherwise, and without the prior), and the paper's pool of the ``2d`` most recent transitions of each skill
  (exact window, no prior);
* ``no change``, a per-primitive least-squares affine map (normalised space, ridge 1e-2 per sample) and one
  MLP of TD-MPC2's dynamics width (input ``[z, onehot(k)]``, 2 hidden layers of 512 with LayerNorm and Mish,
  output ``z' - z``; Adam).

Errors are held-out RMSE in units of the training observations' std (RMSE of normalised observations), at one
step and at five steps (open loop along held-out windows inside one episode, with the executed skills), and
their ratio to no change. Costs are microseconds per sample of a batch of 512 on one thread.

The usability study refits each skill's rotation from ``f d`` consecutive training transitions of that skill
(f = 1, 2, 4, 8, 16, up to three disjoint blocks per skill) and relates its held-out one-step error (ratio to
no change on that skill's held-out steps) to ``f`` and to the conditioning of ``B`` (smallest / largest
singular value), with and without the priors (the ``identity_prior=c`` fits are the library's
``RotationWorldModel.fit`` under the default model's embedding); and evaluates usability rules
(``count >= c d`` and ``s_min / s_max >= tau``, fallback to no change otherwise).

Collected transitions and SILEO runs are cached under ``benchmarks/.cache/`` (gitignored).

Usage::

    python benchmarks/bench_model_quality.py                      # everything, writes model_quality.{md,png}
    python benchmarks/bench_model_quality.py --quick              # walker, seconds, a temporary cache (tests)
    python benchmarks/bench_model_quality.py --tasks walker-walk --regimes random held
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import torch  # noqa: E402
from _machine import machine  # noqa: E402
from _primitive_runs import roll_out  # noqa: E402
from _quick import parse_args, quick_dir  # noqa: E402
from _timing import race  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_sileo import RotationWorldModel  # noqa: E402
from torchrl_sileo.geometry import geodesic_distance, project_to_so, solve_wahba  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CACHE = HERE / ".cache"
TASKS = {"walker-walk": 24, "humanoid-walk": 67, "dog-run": 223}
REGIMES = ("random", "held", "agent")
NUM_PRIMITIVES = 8
RUN_LENGTHS = (5, 20)
HORIZON = 5
# Priors: ("abs", c) is the library's identity_prior=c (B + c I, m = c n pseudo "no change" transitions);
# ("prop", lam) adds lam * count / n * I (not in the library). The library's default is identity_prior=2.
PRIORS = (("prop", 0.1), ("prop", 0.3), ("prop", 1.0), ("abs", 1.0), ("abs", 2.0), ("abs", 4.0))
NO_PRIOR = ("abs", 0.0)
DEFAULT_PRIOR = ("abs", 2.0)  # RotationWorldModel's identity_prior default
STUDY_FACTORS = (1, 2, 4, 8, 16)
# Ridge of the affine baseline per sample (standardised inputs): of 1e-6, 1e-3, 1e-2, 1e-1, the one within 1 % of
# the best on walker random, humanoid held and dog random (1e-6 overfits dog's 4.5d transitions per skill: 1.14).
AFFINE_RIDGE = 1e-2
STUDY_BLOCKS = 3
RULE_COUNTS = (1.0, 2.0, 4.0, 8.0)
RULE_TAUS = (0.0, 1e-4, 1e-3, 1e-2)
# Episodes collected per task for the fixed-primitive regimes (train, held out) and the SILEO run's settings.
EPISODES = {"walker-walk": (12, 4), "humanoid-walk": (11, 3), "dog-run": (16, 4)}
AGENT_PRETRAIN_STEPS = (
    1500  # agent.skills.pretrain_steps of the shared runs (bench_skill_planner.TRAIN_OVERRIDES)
)
AGENT_HELD_OUT = 1 / 3  # share of the skill-phase episodes held out


def prior_name(prior: tuple[str, float]) -> str:
    kind, value = prior
    return f"prop lam={value:g}" if kind == "prop" else f"identity_prior={value:g}"


def proportional_prior(b: torch.Tensor, count: torch.Tensor, lam: float) -> torch.Tensor:
    """``B + lam (count / n) I``, batched: the one prior the library does not have."""
    eye = torch.eye(b.shape[-1], dtype=b.dtype, device=b.device)
    return b + (lam * count / b.shape[-1])[..., None, None] * eye


# ------------------------------------------------------------------------------------------------ data
@dataclass
class Split:
    """Transitions, flat in time order: ``obs``, ``nxt`` ``(N, d)``, ``skill``, ``episode`` ``(N,)``."""

    obs: torch.Tensor
    nxt: torch.Tensor
    skill: torch.Tensor
    episode: torch.Tensor

    def windows(self, horizon: int) -> torch.Tensor:
        """Start indices of ``horizon`` consecutive transitions of one episode, chained obs -> next obs."""
        n = self.obs.shape[0] - horizon + 1
        if n <= 0:
            return torch.zeros(0, dtype=torch.long)
        ok = torch.ones(n, dtype=torch.bool)
        for j in range(1, horizon):
            same = self.episode[j : j + n] == self.episode[:n]
            chained = (self.obs[j : j + n] == self.nxt[j - 1 : j - 1 + n]).all(-1)
            ok &= same & chained
        return ok.nonzero().squeeze(-1)


@dataclass
class Dataset:
    task: str
    regime: str
    train: Split
    test: Split
    num_skills: int
    note: str = ""
    extra: dict = field(default_factory=dict)


def _skill_schedule(regime: str, steps: int, generator: torch.Generator) -> torch.Tensor:
    if regime == "random":
        return torch.randint(NUM_PRIMITIVES, (steps,), generator=generator)
    out: list[torch.Tensor] = []
    total = 0
    while total < steps:
        k = int(torch.randint(NUM_PRIMITIVES, (1,), generator=generator))
        length = int(torch.randint(RUN_LENGTHS[0], RUN_LENGTHS[1] + 1, (1,), generator=generator))
        out.append(torch.full((length,), k))
        total += length
    return torch.cat(out)[:steps]


def collect_fixed(task: str, regime: str, episodes: int, steps: int, seed: int) -> dict[str, torch.Tensor]:
    """Roll out ``episodes`` episodes of the fixed random primitives (cached)."""
    path = CACHE / f"transitions_{task}_{regime}_e{episodes}_t{steps}_s{seed}.pt"
    if path.exists():
        return torch.load(path)
    from torchrl_sileo.envs import make_dmc_env

    env = make_dmc_env(task, episode_length=steps)
    env.set_seed(seed + (0 if regime == "random" else 1000))
    action_dim = env.action_spec.shape[-1]
    g = torch.Generator().manual_seed(seed)
    primitives = torch.rand(NUM_PRIMITIVES, action_dim, generator=g) * 2 - 1
    schedule_g = torch.Generator().manual_seed(seed + (1 if regime == "random" else 2))
    skills = torch.stack([_skill_schedule(regime, steps, schedule_g) for _ in range(episodes)])
    obs, nxt, _ = roll_out(env, primitives, skills, f"collect {task} {regime}")
    env.close()
    data = {"obs": obs, "nxt": nxt, "skill": skills, "primitives": primitives}
    CACHE.mkdir(parents=True, exist_ok=True)
    torch.save(data, path)
    return data


def fixed_dataset(task: str, regime: str, quick: bool, seed: int) -> Dataset:
    train_e, test_e = (3, 1) if quick else EPISODES[task]
    steps = 100 if quick else 500
    data = collect_fixed(task, regime, train_e + test_e, steps, seed)
    episode = torch.arange(train_e + test_e)[:, None].expand(-1, steps)

    def split(sl: slice) -> Split:
        return Split(
            *(t[sl].reshape(-1, *t.shape[2:]) for t in (data["obs"], data["nxt"], data["skill"], episode))
        )

    return Dataset(
        task, regime, split(slice(0, train_e)), split(slice(train_e, None)), NUM_PRIMITIVES,
        note=f"{train_e} training / {test_e} held-out episodes of {steps} steps",
    )  # fmt: skip


def agent_run(task: str, quick: bool, seed: int) -> Path:
    """The SILEO run of the agent regime: the CPU-small run of ``bench_skill_planner.py`` (the walker budget of
    ``configs/transfer.yaml``), trained once and shared by both benchmarks; its run dir."""
    from bench_skill_planner import ensure_run

    return ensure_run(seed, quick, task)


def agent_dataset(task: str, quick: bool, seed: int) -> Dataset:
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    run_dir = agent_run(task, quick, seed)
    # The storage must have the capacity of the run's buffer (trainer.py: min(buffer_size, steps + num_envs)).
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False, mmap=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(state["capacity"]))
    buffer.loads(run_dir / "checkpoint" / "buffer")
    data = buffer.storage[: len(buffer)]
    data = data[data["primitive"] >= 0]
    primitive = data["primitive"].long()
    used, skill = torch.unique(primitive, return_inverse=True)  # library slots -> 0..K-1
    episode = data["episode"].long()
    episodes = torch.unique(episode)
    num_test = max(1, round(AGENT_HELD_OUT * len(episodes)))
    is_test = torch.isin(episode, episodes[-num_test:])
    obs, nxt = data["observation"].float(), data["next", "observation"].float()

    def split(mask: torch.Tensor) -> Split:
        return Split(obs[mask], nxt[mask], skill[mask], episode[mask])

    skills_csv = run_dir / "skills.csv"
    agent_metrics = []
    if skills_csv.exists():
        import csv

        with skills_csv.open() as f:
            agent_metrics = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(f)]
    return Dataset(
        task, "agent", split(~is_test), split(is_test), len(used), extra={"skills_csv": agent_metrics},
        note=(
            f"SILEO run {run_dir.name}: {len(episodes) - num_test} training / {num_test} held-out skill-phase "
            f"episodes, {len(used)} primitives executed (library slots {used.tolist()})"
        ),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------- models
class Normaliser:
    """Mean and std of the training observations: the error unit."""

    def __init__(self, x: torch.Tensor) -> None:
        self.mean = x.mean(0)
        self.std = x.std(0).clamp_min(1e-6)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean


class RotationPredictor:
    """Rotations ``R (K, n, n)`` with a usable mask, applied in a :class:`RotationWorldModel`'s embedding."""

    def __init__(self, model: RotationWorldModel, rotations: torch.Tensor, usable: torch.Tensor) -> None:
        self.model = model
        self.rotations = rotations.to(model.rotations.dtype)
        self.usable = usable.clone()

    def __call__(self, x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        out = x.clone()
        y = self.model.embed(x)
        for k in torch.unique(skill).tolist():
            if not bool(self.usable[k]):
                continue
            mask = skill == k
            out[mask] = self.model.unembed(y[mask] @ self.rotations[k].mT).to(x.dtype)
        return out


def fit_rotation_model(train: Split, k: int, d: int, **kwargs) -> RotationWorldModel:
    model = RotationWorldModel(d, k, **kwargs)
    model.observe(TensorDict({"observation": train.obs, "skill": train.skill, ("next", "observation"): train.nxt},
                             [train.obs.shape[0]]))  # fmt: skip
    model.solve()
    return model


def library_predictor(model: RotationWorldModel) -> RotationPredictor:
    """The model's own rotations and usability rule (``usable_mask``)."""
    return RotationPredictor(model, model.rotations, model.usable_mask)


def proportional(model: RotationWorldModel, lam: float) -> RotationPredictor:
    """The model's accumulators solved with the proportional prior (float64), usable where unique."""
    b, count = model.primitives.accumulator.B.double(), model.primitives.accumulator.count.double()
    rotation, unique = solve_wahba(proportional_prior(b, count, lam))
    return RotationPredictor(model, rotation, unique & (count > 0))


def library_fit(model: RotationWorldModel, x: torch.Tensor, x_next: torch.Tensor, prior: float):
    """Rotation and uniqueness of one skill fitted by the library (``RotationWorldModel.fit``, float64) from
    ``x -> x_next`` under ``model``'s embedding, with ``identity_prior=prior``."""
    one = RotationWorldModel(model.observation_dim, 1, identity_prior=prior, min_transitions=0,
                             dtype=torch.float64)  # fmt: skip
    one.embedding.load_state_dict(model.embedding.state_dict())
    one.fit(one.transitions_batch(x.double(), torch.zeros(len(x), dtype=torch.long), x_next.double()))
    return one.rotations[0], bool(one.primitives.unique[0])


def angle_from_identity(r: torch.Tensor) -> torch.Tensor:
    """Geodesic distance ``|log R|_F`` from the identity (float64, re-projected onto SO(n) first)."""
    r = project_to_so(r.double())
    return geodesic_distance(torch.eye(r.shape[-1], dtype=torch.float64).expand_as(r), r)


def conditioning(b: torch.Tensor) -> torch.Tensor:
    s = torch.linalg.svdvals(b)
    return s[..., -1] / s[..., 0].clamp_min(1e-300)


def pool_predictor(model: RotationWorldModel, train: Split, size: int) -> RotationPredictor:
    """The paper's pool: Wahba on the ``size`` most recent training transitions of each skill."""
    k, n = model.max_skills, model.sphere_dim
    b = torch.zeros(k, n, n, dtype=torch.float64)
    count = torch.zeros(k, dtype=torch.float64)
    y, y_next = model.embed(train.obs).double(), model.embed(train.nxt).double()
    for s in range(k):
        idx = (train.skill == s).nonzero().squeeze(-1)[-size:]
        b[s] = y_next[idx].mT @ y[idx]
        count[s] = len(idx)
    rotation, unique = solve_wahba(b)
    return RotationPredictor(model, rotation, unique & (count > 0))


class AffinePredictor:
    """Per-skill ridge least squares ``z' - z ~ [z, 1] W_k`` in normalised space (defined for any count)."""

    def __init__(self, norm: Normaliser, train: Split, k: int) -> None:
        self.norm = norm
        z, dz = norm(train.obs).double(), (norm(train.nxt) - norm(train.obs)).double()
        x = torch.cat([z, torch.ones_like(z[:, :1])], 1)
        self.weights = torch.zeros(k, x.shape[1], z.shape[1], dtype=torch.float64)
        for s in range(k):
            xs, ys = x[train.skill == s], dz[train.skill == s]
            if len(xs) == 0:
                continue
            gram = xs.mT @ xs + AFFINE_RIDGE * len(xs) * torch.eye(x.shape[1], dtype=torch.float64)
            self.weights[s] = torch.linalg.solve(gram, xs.mT @ ys)
        self.weights = self.weights.float()

    def __call__(self, x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        z = self.norm(x)
        out = z.clone()
        ones = torch.ones_like(z[:, :1])
        for s in torch.unique(skill).tolist():
            mask = skill == s
            out[mask] = z[mask] + torch.cat([z[mask], ones[mask]], 1) @ self.weights[s]
        return self.norm.inverse(out)


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Draw from ``seed`` alone inside the block (weights built there do not depend on what ran before in the
    process), and leave the global random state as it was."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        yield


class MLPPredictor(nn.Module):
    """One MLP of TD-MPC2's dynamics width conditioned on the primitive: ``z' = z + f([z, onehot(k)])``, its
    weights drawn from ``seed`` alone (not from what ran before it in the process)."""

    def __init__(self, norm: Normaliser, d: int, k: int, seed: int, hidden: int = 512) -> None:
        super().__init__()
        self.norm, self.k = norm, k
        layers: list[nn.Module] = []
        width = d + k
        with seeded(seed):
            for _ in range(2):
                layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.Mish()]
                width = hidden
            layers.append(nn.Linear(width, d))
        self.net = nn.Sequential(*layers)

    def delta(self, z: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, nn.functional.one_hot(skill, self.k).to(z)], -1))

    def fit(self, train: Split, steps: int, batch: int, seed: int) -> float:
        g = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        z, z_next, skill = self.norm(train.obs), self.norm(train.nxt), train.skill
        opt = torch.optim.Adam(self.parameters(), lr=1e-3)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        start = time.perf_counter()
        for _ in tqdm(range(steps), desc="train MLP", leave=False):
            idx = torch.randint(z.shape[0], (batch,), generator=g)
            loss = (z[idx] + self.delta(z[idx], skill[idx]) - z_next[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        return time.perf_counter() - start

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        z = self.norm(x)
        return self.norm.inverse(z + self.delta(z, skill))


def no_change(x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
    return x.clone()


# ---------------------------------------------------------------------------------------------- errors
def rollout_error(predict, test: Split, norm: Normaliser, starts: torch.Tensor, horizon: int) -> float:
    """RMSE (normalised units) of the ``horizon``-step open-loop prediction from ``starts``."""
    if len(starts) == 0:
        return float("nan")
    x = test.obs[starts]
    with torch.no_grad():
        for j in range(horizon):
            x = predict(x, test.skill[starts + j])
    target = test.nxt[starts + horizon - 1]
    return float((norm(x) - norm(target)).pow(2).mean().sqrt())


def per_sample_us(predict, d: int, k: int, norm: Normaliser, repeats: int) -> float:
    g = torch.Generator().manual_seed(0)
    x = norm.inverse(torch.randn(512, d, generator=g))
    skill = torch.randint(k, (512,), generator=g)
    with torch.no_grad():
        best, _ = race(lambda: predict(x, skill), lambda: None, repeats)
    return best / 512 * 1e6


@dataclass
class Row:
    name: str
    usable: float  # share of held-out steps with a usable rotation (nan for other models)
    usable_2d: float  # the same, among held-out steps whose skill has >= 2d training transitions
    one: float
    five: float
    us: float
    one_in_range: float  # one-step RMSE on the held-out steps inside the training range (every dimension)
    extra: str = ""


# ----------------------------------------------------------------------------------------- one dataset
def evaluate(ds: Dataset, args) -> tuple[list[Row], dict]:
    d = ds.train.obs.shape[-1]
    k = ds.num_skills
    norm = Normaliser(ds.train.obs)
    train, test = ds.train, ds.test
    starts = test.windows(HORIZON)
    counts = torch.bincount(train.skill, minlength=k).double()
    lo, hi = train.obs.min(0).values, train.obs.max(0).values
    in_range = ((test.obs >= lo) & (test.obs <= hi)).all(-1).nonzero().squeeze(-1)
    rows: list[Row] = []

    def usable_share(usable: torch.Tensor) -> tuple[float, float]:
        u = usable[test.skill]
        enough = counts[test.skill] >= 2 * d
        return float(u.double().mean()), float(u[enough].double().mean()) if bool(enough.any()) else math.nan

    rot_us = None

    def add(name: str, predict, usable=None, us=None, extra: str = "") -> None:
        one = rollout_error(predict, test, norm, torch.arange(test.obs.shape[0]), 1)
        five = rollout_error(predict, test, norm, starts, HORIZON)
        one_in = rollout_error(predict, test, norm, in_range, 1)
        u, u2 = usable_share(usable) if usable is not None else (math.nan, math.nan)
        rows.append(Row(name, u, u2, one, five, us if us is not None else math.nan, one_in, extra))

    add("no change", no_change, us=per_sample_us(no_change, d, k, norm, args.repeats))
    default = fit_rotation_model(train, k, d)  # the library's defaults
    default.validate_inputs = False
    rot_us = per_sample_us(default.predict, d, k, norm, args.repeats)
    base = library_predictor(default)
    plain = fit_rotation_model(train, k, d, identity_prior=0.0, min_transitions=0)
    cond = conditioning(plain.primitives.accumulator.B.double())
    angle = angle_from_identity(plain.rotations)
    diag = {"count_over_d": (counts / d).tolist(), "cond": cond.tolist(), "angle": angle.tolist(),
            "unique": plain.primitives.unique.tolist(), "angle_default": angle_from_identity(default.rotations).tolist()}  # fmt: skip
    add(f"rotation, defaults (identity_prior={default.primitives.identity_prior:g}, min_transitions=2d={default.primitives.min_transitions})",
        base, base.usable, rot_us)  # fmt: skip
    add("rotation, identity_prior=0, min_transitions=0 (paper: plain Wahba)", library_predictor(plain),
        plain.usable_mask, rot_us)  # fmt: skip
    for name, kwargs in (
        ("identity_prior=0 (min_transitions=2d)", {"identity_prior": 0.0}),
        ("identity_prior=1", {"identity_prior": 1.0}),
        ("identity_prior=4", {"identity_prior": 4.0}),
        ("identity_prior=2, min_transitions=0", {"min_transitions": 0}),
        ("identity_prior=2, min_transitions=4d", {"min_transitions": 4 * d}),
    ):
        m = fit_rotation_model(train, k, d, **kwargs)
        add(f"rotation, {name}", library_predictor(m), m.usable_mask, rot_us)
    for kind, lam in PRIORS:
        if kind == "prop":
            p = proportional(plain, lam)
            add(f"rotation + {prior_name((kind, lam))} (not in the library)", p, p.usable, rot_us)
    lam = 1 - 1 / (2 * d)
    # The count rule counts without forgetting, so a forgetting model's skills are usable after 2d transitions.
    forget = fit_rotation_model(train, k, d, forgetting=lam)
    add(f"rotation, forgetting 1-1/(2d)={lam:.4f} (defaults otherwise)", library_predictor(forget),
        forget.usable_mask, rot_us)  # fmt: skip
    forget0 = fit_rotation_model(train, k, d, forgetting=lam, identity_prior=0.0, min_transitions=0)
    add("rotation, forgetting, identity_prior=0, min_transitions=0", library_predictor(forget0),
        forget0.usable_mask, rot_us)  # fmt: skip
    pool = pool_predictor(default, train, 2 * d)
    add("rotation, pool of 2d most recent (no prior)", pool, pool.usable, rot_us)
    affine = AffinePredictor(norm, train, k)
    add("affine (least squares)", affine, us=per_sample_us(affine, d, k, norm, args.repeats))
    mlp = MLPPredictor(norm, d, k, args.seed)
    seconds = mlp.fit(train, args.mlp_steps, 256, args.seed)
    mlp.eval()
    add("MLP 2x512 (TD-MPC2 width)", mlp, us=per_sample_us(mlp, d, k, norm, args.repeats),
        extra=f"trained {args.mlp_steps} Adam steps of 256 in {seconds:.1f} s")  # fmt: skip
    study = usability_study(ds, default, norm)
    return rows, {"diag": diag, "study": study, "windows": len(starts), "d": d, "k": k, **ds.extra,
                  "in_range": len(in_range) / test.obs.shape[0]}  # fmt: skip


def usability_study(ds: Dataset, model: RotationWorldModel, norm: Normaliser) -> list[dict]:
    """Refit each skill from blocks of ``f d`` consecutive training transitions; held-out error of each fit."""
    train, test = ds.train, ds.test
    d = model.observation_dim
    y, y_next = model.embed(train.obs).double(), model.embed(train.nxt).double()
    variants = [NO_PRIOR, *PRIORS]
    fits = []
    for s in range(ds.num_skills):
        idx = (train.skill == s).nonzero().squeeze(-1)
        test_mask = test.skill == s
        if not bool(test_mask.any()):
            continue
        tx, ty = test.obs[test_mask], test.nxt[test_mask]
        base = float((norm(tx) - norm(ty)).pow(2).mean())
        for f in STUDY_FACTORS:
            m = f * d
            blocks = min(STUDY_BLOCKS, len(idx) // m)
            for j in range(blocks):
                offset = 0 if blocks == 1 else j * (len(idx) - m) // (blocks - 1)
                block = idx[offset : offset + m]
                b = y_next[block].mT @ y[block]
                count = torch.tensor(float(m), dtype=torch.float64)
                unique = bool(solve_wahba(b)[1])
                fit = {"skill": s, "f": f, "cond": float(conditioning(b)), "unique": unique, "base": base,
                       "n_test": int(test_mask.sum()), "mse": {}, "angle": {}}  # fmt: skip
                for prior in variants:
                    kind, value = prior
                    if kind == "abs":
                        rotation, _ = library_fit(model, train.obs[block], train.nxt[block], value)
                    else:
                        rotation, _ = solve_wahba(proportional_prior(b, count, value))
                    pred = RotationPredictor(model, rotation[None], torch.ones(1, dtype=torch.bool))
                    out = pred(tx, torch.zeros(len(tx), dtype=torch.long))
                    fit["mse"][prior_name(prior)] = float((norm(out) - norm(ty)).pow(2).mean())
                    fit["angle"][prior_name(prior)] = float(angle_from_identity(rotation))
                fits.append(fit)
    return fits


# ---------------------------------------------------------------------------------------------- report
def fmt(x: float, spec: str = ".3f") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def pct(v: float) -> str:
    return "—" if math.isnan(v) else f"{100 * v:.0f} %"


def main_table(rows: list[Row], in_range: float) -> list[str]:
    base = rows[0]
    lines = [
        "| model | usable steps | usable, skill >= 2d | 1-step RMSE | / no change | 5-step RMSE | / no change "
        f"| 1 step / no change, in training range ({100 * in_range:.0f} % of steps) | us/sample (512, 1 thread) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name}{' (' + r.extra + ')' if r.extra else ''} | {pct(r.usable)} | {pct(r.usable_2d)} "
            f"| {fmt(r.one)} | **{fmt(r.one / base.one)}** | {fmt(r.five)} | {fmt(r.five / base.five)} "
            f"| {fmt(r.one_in_range / base.one_in_range)} | {fmt(r.us, '.2f')} |"
        )
    return lines


def pooled(fits: list[dict], name: str) -> tuple[float, float, float]:
    """Pooled RMSE ratio, median per-fit ratio and share of fits better than no change."""
    if not fits:
        return math.nan, math.nan, math.nan
    num = sum(f["mse"][name] * f["n_test"] for f in fits)
    den = sum(f["base"] * f["n_test"] for f in fits)
    ratios = torch.tensor([math.sqrt(f["mse"][name] / f["base"]) for f in fits])
    return math.sqrt(num / den), float(ratios.median()), float((ratios < 1).double().mean())


COND_BINS = (-math.inf, -6.0, -4.0, -3.0, -2.0, -1.0, 0.0)


def study_tables(fits: list[dict], d: int) -> list[str]:
    names = [prior_name(p) for p in (NO_PRIOR, *PRIORS)]
    lines = [
        "Held-out one-step RMSE / no change of a skill's rotation refitted from `f d` consecutive training "
        "transitions (pooled over fits; median per fit in parentheses):",
        "",
        "| transitions | fits | unique | median s_min/s_max | median angle (rad) | "
        + " | ".join(names) + " |",
        "|---|---|---|---|---|" + "---|" * len(names),
    ]  # fmt: skip
    for f in STUDY_FACTORS:
        sel = [x for x in fits if x["f"] == f]
        if not sel:
            continue
        cells = []
        for name in names:
            p, med, _ = pooled(sel, name)
            cells.append(f"{fmt(p)} ({fmt(med)})")
        cond = float(torch.tensor([x["cond"] for x in sel]).median())
        ang = float(torch.tensor([x["angle"][prior_name(NO_PRIOR)] for x in sel]).median())
        uniq = sum(x["unique"] for x in sel) / len(sel)
        lines.append(f"| {f}d = {f * d} | {len(sel)} | {100 * uniq:.0f} % | {cond:.1e} | {ang:.2f} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    lines += ["", "The same by conditioning of B (smallest / largest singular value, without the prior):", "",
              "| log10 s_min/s_max | fits | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]  # fmt: skip
    for lo, hi in zip(COND_BINS[:-1], COND_BINS[1:], strict=True):
        sel = [x for x in fits if lo < math.log10(max(x["cond"], 1e-300)) <= hi]
        if not sel:
            continue
        cells = [f"{fmt(pooled(sel, name)[0])} ({fmt(pooled(sel, name)[1])})" for name in names]
        lines.append(f"| ({lo:g}, {hi:g}] | {len(sel)} | " + " | ".join(cells) + " |")
    lines += ["", "Usability rules on these fits (unusable fits fall back to no change): share of fits usable, "
              "pooled RMSE / no change, without prior | with the default identity_prior=2:", "",
              "| rule | " + " | ".join(f"tau={t:g}" for t in RULE_TAUS) + " |", "|---|" + "---|" * len(RULE_TAUS)]  # fmt: skip
    rec = prior_name(DEFAULT_PRIOR)
    for c in RULE_COUNTS:
        cells = []
        for tau in RULE_TAUS:
            ok = [x for x in fits if x["f"] >= c and x["cond"] >= tau]
            share = len(ok) / max(len(fits), 1)
            r0 = rule_ratio(fits, c, tau, prior_name(NO_PRIOR))
            r1 = rule_ratio(fits, c, tau, rec)
            cells.append(f"{100 * share:.0f} %: {fmt(r0)} / {fmt(r1)}")
        lines.append(f"| count >= {c:g}d | " + " | ".join(cells) + " |")
    return lines


def rule_ratio(fits: list[dict], c: float, tau: float, name: str) -> float:
    if not fits:
        return math.nan
    num = sum(
        (x["mse"][name] if (x["f"] >= c and x["cond"] >= tau) else x["base"]) * x["n_test"] for x in fits
    )
    den = sum(x["base"] * x["n_test"] for x in fits)
    return math.sqrt(num / den)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(results)
    colours = plt.get_cmap("tab10").colors
    fig, axes = plt.subplots(2, 2, figsize=(15, 10.5))
    rec = prior_name(DEFAULT_PRIOR)
    show = [("rotation, defaults", "rotation, defaults (identity_prior=2, >= 2d)"),
            ("rotation, identity_prior=0, min_transitions=0", "rotation, plain Wahba (identity_prior=0)"),
            ("affine (least squares)", "affine (ridge least squares)"), ("MLP 2x512 (TD-MPC2 width)", "MLP 2x512")]  # fmt: skip
    top = 2.0
    for ax, attr, title in (
        (axes[0, 0], "one", "one step"),
        (axes[0, 1], "five", f"{HORIZON} steps, open loop"),
    ):
        width = 0.8 / len(show)
        for i, (name, label) in enumerate(show):
            xs, vals = [], []
            for j, key in enumerate(keys):
                rows = results[key][0]
                row = next(r for r in rows if r.name.startswith(name))
                xs.append(j + (i - (len(show) - 1) / 2) * width)
                vals.append(getattr(row, attr) / getattr(rows[0], attr))
            ax.bar(xs, [min(v, top) for v in vals], width, label=label, color=colours[i])
            for x, v in zip(xs, vals, strict=True):
                if v > top:
                    ax.text(x, top * 0.98, f"{v:.1f}", ha="center", va="top", fontsize=7, rotation=90)
        ax.axhline(1.0, color="k", lw=1, ls="--")
        ax.set_ylim(0, top)
        ax.set_xticks(range(len(keys)), [f"{t}\n{r}" for t, r in keys], fontsize=8)
        ax.set_ylabel("held-out RMSE / RMSE of 'no change'")
        ax.set_title(f"Held-out error at {title}, ratio to predicting no change (below the dashed line: better)",
                     fontsize=10)  # fmt: skip
        ax.legend(fontsize=8, loc="upper left")
    ax = axes[1, 0]
    for i, key in enumerate(keys):
        fits = results[key][1]["study"]
        fs = [f for f in STUDY_FACTORS if any(x["f"] == f for x in fits)]
        for prior, ls in ((NO_PRIOR, "-"), (DEFAULT_PRIOR, "--")):
            vals = [pooled([x for x in fits if x["f"] == f], prior_name(prior))[0] for f in fs]
            ax.plot(fs, vals, ls, marker="o", color=colours[i % 10], ms=4)
        ax.plot([], [], color=colours[i % 10], label=f"{key[0]} {key[1]}")
    ax.plot([], [], "k-", label="identity_prior=0")
    ax.plot([], [], "k--", label=f"prior {rec}")
    ax.axhline(1.0, color="k", lw=1)
    ax.set_xscale("log", base=2)
    ax.set_xticks(STUDY_FACTORS, [f"{f}d" for f in STUDY_FACTORS])
    ax.set_ylim(0.8, 2.0)
    ax.set_xlabel("training transitions of the skill (consecutive), in units of d")
    ax.set_ylabel("held-out RMSE / 'no change' (pooled over refits)")
    ax.set_title("Usability: a skill's rotation refitted from f d transitions, without (solid) and with (dashed) "
                 "the prior", fontsize=10)  # fmt: skip
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1, 1]
    for i, key in enumerate(keys):
        fits = results[key][1]["study"]
        cond = [max(x["cond"], 1e-19) for x in fits]
        ax.scatter(cond, [math.sqrt(x["mse"][prior_name(NO_PRIOR)] / x["base"]) for x in fits], s=9, marker="o",
                   color=colours[i % 10], alpha=0.6)  # fmt: skip
        ax.scatter(cond, [math.sqrt(x["mse"][rec] / x["base"]) for x in fits], s=12, marker="x",
                   color=colours[i % 10], alpha=0.6, label=f"{key[0]} {key[1]}")  # fmt: skip
    ax.axhline(1.0, color="k", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(
        "conditioning of B: smallest / largest singular value (without the prior; 1e-18: rank-deficient)"
    )
    ax.set_ylabel("held-out RMSE / 'no change' (one refit)")
    ax.set_title(f"Each refit's error vs the conditioning of its B: dots identity_prior=0, crosses {rec}",
                 fontsize=10)  # fmt: skip
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    global CACHE
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="*", choices=list(TASKS), default=list(TASKS))
    parser.add_argument("--regimes", nargs="*", choices=REGIMES, default=list(REGIMES))
    parser.add_argument("--agent-tasks", nargs="*", choices=list(TASKS), default=["walker-walk"],
                        help="tasks for which the 'agent' regime runs the train recipe (CPU minutes each)")  # fmt: skip
    parser.add_argument("--agent-seeds", nargs="*", type=int, default=[1, 2, 3],
                        help="seeds of the agent regime's runs (those of bench_skill_planner.py)")  # fmt: skip
    parser.add_argument("--mlp-steps", type=int, default=None, help="Adam steps of the MLP (default 2000)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "model_quality")
    parser.add_argument(
        "--report-only", action="store_true", help="rewrite the .md and .png from the last run"
    )
    parser.add_argument(
        "--update",
        action="store_true",
        help="merge these tasks and regimes into the last run's results (the others are kept) and rewrite the report",
    )
    args = parse_args(
        parser, {"tasks": ["walker-walk"], "agent_seeds": [1]}
    )  # --quick: tiny, writes no report
    dump = CACHE / "model_quality_results.pt"
    if args.report_only:
        saved = torch.load(dump, weights_only=False)
        write_report(saved["args"], saved["results"], saved["notes"], saved["elapsed"], saved["machine"])
        plot(saved["results"], args.out.with_suffix(".png"))
        return
    torch.set_num_threads(1)
    if args.mlp_steps is None:
        args.mlp_steps = 50 if args.quick else 2000
    if args.quick:
        args.repeats = 2
        CACHE = quick_dir()  # a fresh temporary cache: a smoke run leaves benchmarks/.cache alone
    started = time.perf_counter()
    results: dict[tuple[str, str], tuple[list[Row], dict]] = {}
    notes = {}
    jobs = []
    for task in args.tasks:
        for regime in args.regimes:
            if regime != "agent":
                jobs.append((task, regime, None))
            elif task in args.agent_tasks:
                jobs += [(task, f"agent (seed {s})", s) for s in args.agent_seeds]
    for task, regime, agent_seed in jobs:
        tic = time.perf_counter()
        ds = (agent_dataset(task, args.quick, agent_seed) if agent_seed is not None
              else fixed_dataset(task, regime, args.quick, args.seed))  # fmt: skip
        ds.regime = regime
        rows, info = evaluate(ds, args)
        results[(task, regime)] = (rows, info)
        notes[(task, regime)] = (
            f"{ds.note}; d = {info['d']}, K = {info['k']}, {ds.train.obs.shape[0]} training / "
            f"{ds.test.obs.shape[0]} held-out transitions, {info['windows']} {HORIZON}-step windows; "
            f"{time.perf_counter() - tic:.0f} s"
        )
        print(
            f"\n## {task}, {regime}\n{notes[(task, regime)]}\n"
            + "\n".join(main_table(rows, info["in_range"])),
            flush=True,
        )
        diag = info["diag"]
        print("default fits: count/d " + " ".join(f"{c:.1f}" for c in diag["count_over_d"])
              + "\n  s_min/s_max " + " ".join(f"{c:.0e}" for c in diag["cond"])
              + "\n  angle (rad) " + " ".join(f"{c:.2f}" for c in diag["angle"])
              + "\n  angle, defaults " + " ".join(f"{c:.2f}" for c in diag["angle_default"]))  # fmt: skip
        print("\n".join(study_tables(info["study"], info["d"])), flush=True)
    elapsed = time.perf_counter() - started
    print(f"\ntotal {elapsed:.0f} s")
    if args.quick or not results:
        return
    if args.update and dump.exists():
        saved = torch.load(dump, weights_only=False)
        results, notes = {**saved["results"], **results}, {**saved["notes"], **notes}
        elapsed += saved["elapsed"]
        args.commands = [
            *getattr(saved["args"], "commands", [command_line(saved["args"])]),
            command_line(args),
        ]
    torch.save(
        {"args": args, "results": results, "notes": notes, "elapsed": elapsed, "machine": machine()}, dump
    )
    write_report(args, results, notes, elapsed, machine())
    plot(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out.with_suffix('.md')} and {args.out.with_suffix('.png')}")


SUMMARY_COLUMNS = (
    ("rotation, defaults", "defaults (identity_prior=2, >= 2d)"),
    ("rotation, identity_prior=0, min_transitions=0", "identity_prior=0 (plain Wahba)"),
    ("rotation, identity_prior=1", "identity_prior=1"),
    ("rotation, identity_prior=4", "identity_prior=4"),
    ("rotation + prop lam=0.3", "prop 0.3"),
    ("rotation, forgetting 1-1/(2d)", "forgetting 1-1/(2d)"),
    ("rotation, pool", "pool 2d"),
    ("affine", "affine"),
    ("MLP", "MLP"),
)


def summary_table(results: dict) -> list[str]:
    """One line per task and regime: one-step ratio to no change (5-step in parentheses) of the main rows."""
    lines = [
        "## Summary: held-out RMSE / no change at one step (five steps), and usable share of held-out steps",
        "",
        "| task, regime | " + " | ".join(label for _, label in SUMMARY_COLUMNS)
        + " | usable, defaults: all steps / skill >= 2d | usable, identity_prior=0 |",
        "|---|" + "---|" * (len(SUMMARY_COLUMNS) + 2),
    ]  # fmt: skip
    for (task, regime), (rows, _) in results.items():
        base = rows[0]
        by_prefix = {
            prefix: next(r for r in rows if r.name.startswith(prefix)) for prefix, _ in SUMMARY_COLUMNS
        }
        cells = [f"{fmt(r.one / base.one)} ({fmt(r.five / base.five)})" for r in by_prefix.values()]
        d, p = by_prefix["rotation, defaults"], by_prefix["rotation, identity_prior=0, min_transitions=0"]
        lines.append(f"| {task}, {regime} | " + " | ".join(cells)
                     + f" | {pct(d.usable)} / {pct(d.usable_2d)} | {pct(p.usable)} |")  # fmt: skip
    return lines


def per_task_lines(results: dict) -> list[str]:
    """Per task: rotation (defaults) vs affine vs MLP at one step (five steps), regime by regime."""
    lines = [
        "## Per task: rotation vs affine vs MLP (held-out RMSE / no change, one step (five steps))",
        "",
        "The paper assumes each skill acts as one rotation of the sphere-embedded state. The affine map and the MLP, "
        "fitted to the same transitions, show how much of the predictable change the rotation captures; the last "
        "column is the rotation's gain over no change as a share of the affine map's (negative: worse than no change).",
        "",
        "| task | regime | rotation, defaults | affine | MLP | rotation's share of the affine gain, 1 step |",
        "|---|---|---|---|---|---|",
    ]
    for (task, regime), (rows, _) in sorted(
        results.items(), key=lambda kv: (list(TASKS).index(kv[0][0]), kv[0][1])
    ):
        base = rows[0]
        r = {
            prefix: next(x for x in rows if x.name.startswith(prefix))
            for prefix in ("rotation, defaults", "affine", "MLP")
        }
        cells = [f"{fmt(x.one / base.one)} ({fmt(x.five / base.five)})" for x in r.values()]
        gain_rot, gain_aff = 1 - r["rotation, defaults"].one / base.one, 1 - r["affine"].one / base.one
        share = f"{100 * gain_rot / gain_aff:.0f} %" if gain_aff > 0 else "— (affine worse than no change)"
        lines.append(f"| {task} | {regime} | " + " | ".join(cells) + f" | {share} |")
    return lines


def agent_metrics_lines(info: dict) -> list[str]:
    """The run's own held-out errors (``skills.csv``, ``SileoAgent.metrics``), after its first pruning."""
    rows = [r for r in info.get("skills_csv", []) if r["agent_step"] >= AGENT_PRETRAIN_STEPS]
    if not rows:
        return []
    lines = [
        "The run's own held-out errors (`skills.csv`: `SileoAgent.metrics`, the held-out episodes' skill-phase "
        "steps, L2 in observation units, freshly solved rotations), after its first pruning:",
        "",
        "| agent step | primitives | composites | 1-step error | / no change | 5-step error | / no change |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['agent_step']:.0f} | {r['skills/primitives']:.0f} | {r['skills/composites']:.0f} "
            f"| {fmt(r['skills/model_error_1_step'])} | **{fmt(r['skills/model_error_1_step_vs_no_change'])}** "
            f"| {fmt(r['skills/model_error_5_step'])} | {fmt(r['skills/model_error_5_step_vs_no_change'])} |"
        )
    return [*lines, ""]


def command_line(args) -> str:
    command = "PYTHONPATH=$PWD MUJOCO_GL=egl WANDB_MODE=offline python benchmarks/bench_model_quality.py"
    if set(args.tasks) != set(TASKS) or set(args.regimes) != set(REGIMES):
        command += f" --tasks {' '.join(args.tasks)} --regimes {' '.join(args.regimes)}"
    if getattr(args, "agent_seeds", None) and list(args.agent_seeds) != [1, 2, 3] and "agent" in args.regimes:
        command += f" --agent-seeds {' '.join(map(str, args.agent_seeds))}"
    return command + (" --update" if getattr(args, "update", False) else "")


def _train_command_template() -> list[str]:
    from bench_skill_planner import train_command

    parts = (part.replace(f"{ROOT}/", "") for part in train_command(0))  # paths relative to the repository
    return [part.replace("seed0", "seedN").replace("seed=0", "seed=N") for part in parts]


def write_report(args, results, notes, elapsed: float, machine_line: str) -> None:
    command = "`, then `".join(getattr(args, "commands", [command_line(args)]))
    lines = [
        "# Model quality: the rotation world model on DMControl transitions",
        "",
        "Held-out prediction error of `RotationWorldModel` (one rotation in SO(d+1) per skill, fitted by Wahba's "
        "problem) against predicting no change, a per-primitive least-squares affine map and an MLP of "
        "TD-MPC2's dynamics width; errors are RMSE in units of the training observations' std, at one step "
        f"and {HORIZON} steps open loop, and their ratio to no change (bold: one step). 'usable steps' is the "
        "share of held-out steps whose skill has a usable rotation (the others predict no change). Regimes: "
        f"`random` ({NUM_PRIMITIVES} fixed random primitives, one drawn per step), `held` (each held for "
        f"{RUN_LENGTHS[0]}-{RUN_LENGTHS[1]} steps), `agent` (skill-phase transitions of a short SILEO run). "
        "Action repeat 2. See the module docstring of `benchmarks/bench_model_quality.py` for the details.",
        "",
        f"Command: `{command}` ({elapsed / 60:.1f} min, collection and SILEO runs cached in `benchmarks/.cache/`).",
        "SILEO runs (agent regime, shared with `benchmarks/bench_skill_planner.py`, the CPU-small walker budget of "
        f"`configs/transfer.yaml`): `{' '.join(_train_command_template())}` "
        "(the current agent: rotations fitted from the executed actions, the seed phase left out, the "
        "normalisation refitted at each pruning, every 10th episode held out; the skill phase is agent steps "
        f"{AGENT_PRETRAIN_STEPS}-3000, 6 episodes of 250 steps, the last third held out here).",
        f"Machine: {machine_line}. Date: {datetime.date.today().isoformat()}.",
        "'defaults' are `RotationWorldModel`'s: `identity_prior=2` (B + 2 I) and `min_transitions=2d` (a skill is "
        "usable once it has 2d transitions); the other rotation rows set the library's options explicitly.",
        "",
    ]
    lines += [*summary_table(results), "", *per_task_lines(results), ""]
    for (task, regime), (rows, info) in results.items():
        lines += [
            f"## {task}, {regime}",
            "",
            notes[(task, regime)],
            "",
            *main_table(rows, info["in_range"]),
            "",
            *agent_metrics_lines(info),
        ]
        diag = info["diag"]
        lines += [
            "Fits per skill: count / d " + ", ".join(f"{c:.1f}" for c in diag["count_over_d"])
            + "; s_min/s_max " + ", ".join(f"{c:.0e}" for c in diag["cond"])
            + "; angle from identity (rad), identity_prior=0 " + ", ".join(f"{c:.2f}" for c in diag["angle"])
            + "; with the defaults " + ", ".join(f"{c:.2f}" for c in diag["angle_default"]) + ".",
            "",
            f"### Usability study ({task}, {regime})",
            "",
            *study_tables(info["study"], info["d"]),
            "",
        ]  # fmt: skip
    args.out.with_suffix(".md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
