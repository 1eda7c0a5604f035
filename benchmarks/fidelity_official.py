"""Fidelity against the official TD-MPC2 (``nicklashansen/tdmpc2`` at commit e9f5932), on the CPU.

The official world model and agent are loaded from a checkout, patched in memory only (the files on disk are
not touched): the hard-coded ``'cuda:0'`` devices of ``tdmpc2.py``, ``common/scale.py`` and
``common/buffer.py`` become ``'cpu'``, Adam's ``capturable`` flag is turned off and the world model's
``.to(device)`` is skipped (its Q ensemble holds meta tensors, which cannot be moved). ``gymnasium`` is stubbed
if it is missing (only ``envs/__init__.py`` and its wrappers import it) and the official ``make_env`` gets a fake
DMControl env with walker-walk's sizes, so that its own code sets ``episode_length`` and ``seed_steps``.

Ours is built by the train recipe's builder (``torchrl_sileo.agents.registry.build_tdmpc2``) from our config
(``configs/model/{1M,5M}.yaml`` over ``ModelConfig``, ``AgentConfig``), walker-walk-sized (observation 24,
action 6). The official weights are drawn at a larger scale than TD-MPC2's init (which zeroes the reward and Q
output layers, so that every value would tie), copied into ours, and both sides are compared on the same inputs:

- encoder, dynamics, reward, Q ensemble (all heads; the min/avg rules with the same pair; the target
  network; train mode with the same dropout masks) and policy prior (same noise);
- one full update on the same batch, twice (the second checks Adam's state): every loss term, the gradient
  norms, the clipped gradients each optimiser steps with, the parameters after the step, the target Qs and the
  running value scale. The policy noise, the Q pairs and the dropout masks are pinned on both sides (the
  official layout is time-major, ours batch-major: the same draws are transposed);
- plans with the same seed (both sides take the same random draws in the same order and sizes): the action
  (deterministic and with exploration noise), the warm-start mean, the first step's std (recovered from a pinned
  exploration noise) and a warm-started second plan;
- the rules: config values, discount from the episode length, iterations (+2 when the action dimension is
  >= 20), seed steps, the pre-training burst and the replay buffer's contents, traced through both training
  loops (the official ``OnlineTrainer`` with a fake env and a recording agent; ours with walker-walk and a
  recording agent).

It also times the official ``act`` (one plan) against our planner, alternating, on one thread.
Differences are ``max |ours - official|`` and that divided by ``max |official|`` (tolerance 1e-5 in float32).
The report goes to ``benchmarks/fidelity/official.md``.

Usage::

    PYTHONPATH=. python benchmarks/fidelity_official.py --tdmpc2 path/to/tdmpc2
    PYTHONPATH=. python benchmarks/fidelity_official.py --tdmpc2 PATH --sizes 1M --repeats 3 --no-loop
    TDMPC2_OFFICIAL=PATH python benchmarks/fidelity_official.py --quick   # 1M, one timed plan, no loop traces

``--tdmpc2`` defaults to ``$TDMPC2_OFFICIAL``; without either the script stops at once with a message saying how
to get the checkout. ``--quick`` (``--sizes 1M --repeats 1 --no-loop``) writes its report to a temporary folder.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib
import importlib.util
import inspect
import io
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import tensordict  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from _quick import parse_args, quick_dir  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode  # noqa: E402

from torchrl_sileo.agents.checkpoints import machine as machine_description  # noqa: E402
from torchrl_sileo.agents.registry import build_tdmpc2  # noqa: E402
from torchrl_sileo.agents.tdmpc2 import make_tdmpc2_modules, tdmpc2_discount  # noqa: E402
from torchrl_sileo.agents.tdmpc2_planner import BatchedTdMpc2Planner  # noqa: E402
from torchrl_sileo.config import AgentConfig, ModelConfig, TaskConfig, TrainConfig  # noqa: E402
from torchrl_sileo.config import seed_steps as our_seed_steps  # noqa: E402

OFFICIAL_COMMIT = "e9f5932"
NO_CHECKOUT = (
    "fidelity_official.py compares against a checkout of the official TD-MPC2: pass --tdmpc2 PATH or set "
    f"TDMPC2_OFFICIAL (git clone https://github.com/nicklashansen/tdmpc2 && git -C tdmpc2 checkout {OFFICIAL_COMMIT})."
)
OBS_DIM, ACTION_DIM = 24, 6
TOL = 1e-5
REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "fidelity" / "official.md"
PROBES = (3, 10, 50)  # loop traces: transitions into the episode after the pre-training burst

# (old, new, expected count) per official file: the CPU patches, applied to the source text at import.
PATCHES = {
    "tdmpc2.py": [
        ("torch.device('cuda:0')", "torch.device('cpu')", 1),
        ("device='cuda:0'", "device='cpu'", 1),
        ("capturable=True", "capturable=False", 2),
        ("WorldModel(cfg).to(self.device)", "WorldModel(cfg)", 1),
    ],
    "common/scale.py": [("torch.device('cuda:0')", "torch.device('cpu')", 2)],
    "common/buffer.py": [
        ("torch.device('cuda:0')", "torch.device('cpu')", 1),
        ("torch.cuda.mem_get_info()", "(0, 0)", 1),
        ("'cuda:0' if", "'cpu' if", 1),
    ],
}


# --- loading the official code ----------------------------------------------------------------------------
def check_commit(path: Path) -> str:
    """The checkout's full commit; exits with a message unless it is OFFICIAL_COMMIT with no local edits."""
    try:
        head = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(path), "diff", "--quiet", "HEAD"]).returncode != 0
    except (OSError, subprocess.CalledProcessError) as err:
        raise SystemExit(f"--tdmpc2 {path}: not a git checkout of nicklashansen/tdmpc2 ({err}).") from err
    if not head.startswith(OFFICIAL_COMMIT):
        raise SystemExit(
            f"--tdmpc2 {path} is at commit {head[:12]}; this script compares against {OFFICIAL_COMMIT} only "
            f"(run `git -C {path} checkout {OFFICIAL_COMMIT}`)."
        )
    if dirty:
        raise SystemExit(
            f"--tdmpc2 {path} has local changes to tracked files; compare against a clean checkout."
        )
    if not (path / "tdmpc2" / "tdmpc2.py").exists():
        raise SystemExit(f"--tdmpc2 {path}: no tdmpc2/tdmpc2.py in this checkout.")
    return head


def _load_patched(root: Path, relpath: str, name: str) -> types.ModuleType:
    source = (root / relpath).read_text()
    for old, new, count in PATCHES[relpath]:
        found = source.count(old)
        if found != count:
            raise RuntimeError(f"official {relpath}: expected {count} x {old!r} to patch, found {found}.")
        source = source.replace(old, new)
    module = types.ModuleType(name)
    module.__file__ = str(root / relpath)
    parent, _, child = name.rpartition(".")
    module.__package__ = parent
    sys.modules[name] = module
    exec(compile(source, str(root / relpath), "exec"), module.__dict__)
    if parent:
        setattr(sys.modules[parent], child, module)
    return module


class _GymWrapper:
    """The part of ``gymnasium.Wrapper`` the official wrappers use: ``env`` and attribute forwarding."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


def load_official(path: Path) -> SimpleNamespace:
    """Import the official modules from ``path`` (patched for the CPU in memory)."""
    root = path / "tdmpc2"
    for clash in ("common", "envs", "trainer", "tdmpc2"):
        if clash in sys.modules:
            raise RuntimeError(
                f"a module named {clash!r} is already imported; it would shadow the official one."
            )
    sys.path.insert(0, str(root))
    if importlib.util.find_spec("gymnasium") is None:
        gym = types.ModuleType("gymnasium")
        gym.Wrapper = _GymWrapper
        gym.logger = SimpleNamespace(set_level=lambda level: None)
        sys.modules["gymnasium"] = gym
    # The simulator suites are optional in envs/__init__.py (each import is in a try); the fake env replaces them.
    for suite in ("dmcontrol", "maniskill", "metaworld", "myosuite", "mujoco"):
        sys.modules[f"envs.{suite}"] = None
    common = importlib.import_module("common")
    _load_patched(root, "common/scale.py", "common.scale")
    buffer = _load_patched(root, "common/buffer.py", "common.buffer")
    agent = _load_patched(root, "tdmpc2.py", "tdmpc2")
    return SimpleNamespace(
        root=root,
        MODEL_SIZE=common.MODEL_SIZE,
        math=importlib.import_module("common.math"),
        parser=importlib.import_module("common.parser"),
        buffer=buffer,
        tdmpc2=agent,
        envs=importlib.import_module("envs"),
        timeout=importlib.import_module("envs.wrappers.timeout"),
        online=importlib.import_module("trainer.online_trainer"),
    )


class FakeDMC:
    """The interface of the official ``DMControlWrapper``: numpy in and out, ``(obs, reward, done, info)``.

    The observation holds the action that led to it (first ``action_dim`` entries) and the step count (next
    entry); the reward is the step count. That lets a sampled batch show which action and reward go with which
    observation.
    """

    def __init__(self, obs_dim: int, action_dim: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.obs_dim, self.action_dim, self.count = obs_dim, action_dim, 0
        self.observation_space = SimpleNamespace(shape=(obs_dim,))
        self.action_space = SimpleNamespace(
            shape=(action_dim,), sample=lambda: rng.uniform(-1, 1, action_dim).astype(np.float32)
        )

    def _obs(self, action) -> np.ndarray:
        obs = np.zeros(self.obs_dim, dtype=np.float32)
        obs[: self.action_dim] = action
        obs[self.action_dim] = self.count
        return obs

    def reset(self) -> np.ndarray:
        self.count = 0
        return self._obs(np.zeros(self.action_dim))

    def step(self, action):
        self.count += 1
        return self._obs(action), float(self.count), False, {"terminated": False, "success": 0.0}


def official_cfg(
    off, model_size: int, *, episode_length: int = 500, action_dim: int = ACTION_DIM, **overrides
):
    """The official config for walker-walk: config.yaml through ``parse_cfg`` and ``make_env`` (fake env).

    ``compile`` is set to false: the official default (true) compiles ``_update`` and ``_plan`` with CUDA graphs.
    """
    import hydra.utils

    raw = OmegaConf.load(off.root / "config.yaml")
    raw.pop("defaults")
    raw.task, raw.model_size, raw.compile = "walker-walk", model_size, False
    for key, value in overrides.items():
        raw[key] = value
    original = hydra.utils.get_original_cwd
    hydra.utils.get_original_cwd = tempfile.gettempdir  # parse_cfg builds a work_dir from hydra's cwd
    try:
        cfg = off.parser.parse_cfg(raw)
    finally:
        hydra.utils.get_original_cwd = original
    fake = FakeDMC(OBS_DIM, action_dim)
    off.envs.make_dm_control_env = lambda cfg: off.timeout.Timeout(fake, max_episode_steps=episode_length)
    env = off.envs.make_env(cfg)
    return cfg, env


def make_official_agent(off, cfg):
    with contextlib.redirect_stdout(io.StringIO()):  # it prints the episode length and discount
        return off.tdmpc2.TDMPC2(cfg)


# --- ours -------------------------------------------------------------------------------------------------
def our_model_config(size: str) -> ModelConfig:
    """``configs/model/<size>.yaml`` over ``ModelConfig``, as hydra composes it."""
    raw = OmegaConf.load(REPO / "configs" / "model" / f"{size}.yaml")
    raw.pop("defaults", None)
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), raw))


def make_our_agent(size: str, *, optimized: bool = True, action_dim: int = ACTION_DIM, **agent_overrides):
    """The train recipe's TD-MPC2 agent for walker-walk (discount from the episode length, as the trainer)."""
    cfg = SimpleNamespace(
        model=our_model_config(size), agent=AgentConfig(optimized=optimized, **agent_overrides), device="cpu"
    )
    a, task = cfg.agent, TaskConfig(name="walker-walk")
    discount = tdmpc2_discount(task.episode_length, a.discount_denom, a.discount_min, a.discount_max)
    return build_tdmpc2(cfg, OBS_DIM, action_dim, discount), cfg


# --- parameters -------------------------------------------------------------------------------------------
def _td_leaves(td) -> list[tuple[str, torch.Tensor]]:
    """``(name, tensor)`` of a parameter TensorDict in insertion order, the originals (nn.Parameter) kept."""
    names = list(td.flatten_keys(".").keys())
    return [(name, td.get(tuple(name.split(".")))) for name in names]


def module_pairs(agent, ours) -> dict[str, list[tuple[str, torch.Tensor, torch.Tensor]]]:
    """``{module: [(official name, official tensor, our tensor)]}``, matched by order and checked by shape."""
    m = agent.model
    wm, pi, qs = ours.loss.world_model, ours.loss.policy_prior, ours.loss.q_ensemble
    groups = {
        "encoder": (list(m._encoder["state"].named_parameters()), list(wm.encoder.module.parameters())),
        "dynamics": (list(m._dynamics.named_parameters()), list(wm.dynamics.module.parameters())),
        "reward": (list(m._reward.named_parameters()), list(wm.reward_head.module.parameters())),
        "policy": (list(m._pi.named_parameters()), list(pi.module.network.parameters())),
        "Q ensemble": (_td_leaves(m._Qs.params), [t for _, t in _td_leaves(qs.q_params)]),
        "target Q": (_td_leaves(m._target_Qs_params), [t for _, t in _td_leaves(qs.target_q_params)]),
    }
    pairs = {}
    for group, (official, our) in groups.items():
        if len(official) != len(our):
            raise RuntimeError(f"{group}: {len(official)} official tensors, {len(our)} ours.")
        for (name, a), b in zip(official, our, strict=True):
            if a.shape != b.shape:
                raise RuntimeError(f"{group}.{name}: official shape {tuple(a.shape)}, ours {tuple(b.shape)}.")
        pairs[group] = [(name, a, b) for (name, a), b in zip(official, our, strict=True)]
    return pairs


@torch.no_grad()
def _draw(name: str, t: torch.Tensor, g: torch.Generator) -> None:
    noise = torch.randn(t.shape, generator=g)
    if name.endswith("ln.weight"):
        t.copy_(1 + 0.2 * noise)
    elif name.endswith("bias"):
        t.copy_(0.2 * noise)
    else:  # a Linear weight [(num_q,) out, in]
        t.copy_(noise / math.sqrt(t.shape[-1]))


@torch.no_grad()
def randomize_and_copy(agent, ours, seed: int) -> dict:
    """Draw the official weights (a target Q that differs from the online one), copy them into ours."""
    g = torch.Generator().manual_seed(seed)
    pairs = module_pairs(agent, ours)
    for group in ("encoder", "dynamics", "reward", "policy", "Q ensemble"):
        for name, a, _ in pairs[group]:
            _draw(name, a, g)
    online = dict((name, a) for name, a, _ in pairs["Q ensemble"])
    for name, a, _ in pairs["target Q"]:
        _draw(name, a, g)
        a.mul_(0.1).add_(0.9 * online[name])
    for group in pairs.values():
        for _, a, b in group:
            b.copy_(a)
    detach = [t for _, t in _td_leaves(agent.model._detach_Qs_params)]
    assert all(d.data_ptr() == a.data_ptr() for d, (_, a, _) in zip(detach, pairs["Q ensemble"], strict=True))
    return pairs


def init_summary(agent, ours) -> tuple[bool, float]:
    """Fresh inits: the same tensors are zero / one on both sides; the largest relative gap in weight std."""
    same, worst = True, 0.0
    for group in module_pairs(agent, ours).values():
        for _, a, b in group:
            for value in (0.0, 1.0):
                same &= bool((a == value).all()) == bool((b == value).all())
            if a.ndim >= 2 and a.std() > 0 and not (a == a.flatten()[0]).all():
                worst = max(worst, abs(float(b.float().std() / a.float().std()) - 1))
    return same, worst


# --- comparisons ------------------------------------------------------------------------------------------
class Diff:
    """``max |ours - official|`` and that over ``max |official|``, accumulated over tensors."""

    def __init__(self) -> None:
        self.abs, self.ref = 0.0, 0.0

    def add(self, official, ours) -> Diff:
        a = torch.as_tensor(official).detach().double()
        b = torch.as_tensor(ours).detach().double()
        if a.shape != b.shape:
            raise RuntimeError(f"shapes differ: official {tuple(a.shape)}, ours {tuple(b.shape)}")
        self.abs = max(self.abs, float((a - b).abs().max()) if a.numel() else 0.0)
        self.ref = max(self.ref, float(a.abs().max()) if a.numel() else 0.0)
        return self

    @property
    def rel(self) -> float:
        return self.abs / self.ref if self.ref > 0 else (0.0 if self.abs == 0 else math.inf)


def diff(official, ours) -> Diff:
    return Diff().add(official, ours)


class PinnedDropout(nn.Module):
    """Dropout whose mask comes from ``state.masks[input shape]`` (train mode only): the same on both sides."""

    def __init__(self, p: float, state: SimpleNamespace) -> None:
        super().__init__()
        self.p, self.state = p, state

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return x
        key = tuple(x.shape)
        if key not in self.state.masks:
            raise RuntimeError(f"unexpected train-mode Q call on input {key}")
        self.state.calls.append(key)
        return x * self.state.masks[key]


def pin_dropout(modules, state: SimpleNamespace) -> None:
    for module in modules:
        for parent in list(module.modules()):
            for name, child in list(parent.named_children()):
                if isinstance(child, nn.Dropout) and child.p > 0:
                    setattr(parent, name, PinnedDropout(child.p, state))


@contextlib.contextmanager
def pinned_draws(noise: dict, perms: list, log: list):
    """``torch.randn_like`` returns ``noise[shape]``, ``torch.randperm`` the next of ``perms``; calls logged."""
    randn_like, randperm = torch.randn_like, torch.randperm
    queue = list(perms)

    def fake_randn_like(t, **kwargs):
        log.append(("randn_like", tuple(t.shape)))
        return noise[tuple(t.shape)].to(dtype=t.dtype, device=t.device).clone()

    def fake_randperm(n, **kwargs):
        log.append(("randperm", n))
        return queue.pop(0).clone()

    torch.randn_like, torch.randperm = fake_randn_like, fake_randperm
    try:
        yield
    finally:
        torch.randn_like, torch.randperm = randn_like, randperm
    if queue:
        raise RuntimeError(f"{len(queue)} pinned Q pairs left unused")


@contextlib.contextmanager
def pinned_final_noise(value: torch.Tensor):
    """``torch.randn`` of the exploration noise's size (``[A]`` or ``[1, A]``) returns ``value``; others draw."""
    randn = torch.randn
    sizes = {(value.numel(),), (1, value.numel())}

    def fake_randn(*size, **kwargs):
        shape = tuple(size[0]) if len(size) == 1 and isinstance(size[0], (tuple, list, torch.Size)) else size
        if tuple(int(s) for s in shape) in sizes:
            return value.reshape(shape).clone()
        return randn(*size, **kwargs)

    torch.randn = fake_randn
    try:
        yield
    finally:
        torch.randn = randn


def compare_forward(off, cfg, agent, ours, seed: int) -> tuple[dict[str, Diff], SimpleNamespace]:
    """Each network on the same inputs (eval mode; train mode with pinned dropout for the Q ensemble)."""
    g = torch.Generator().manual_seed(seed)
    m, n, A = agent.model, 64, ACTION_DIM
    wm, pi, qs = ours.loss.world_model, ours.loss.policy_prior, ours.loss.q_ensemble
    obs = torch.randn(n, OBS_DIM, generator=g)
    action = torch.rand(n, A, generator=g) * 2 - 1
    m.eval()
    ours.loss.eval()
    rows = {}
    with torch.no_grad():
        z = m.encode(obs, None)
        rows["encoder: latent"] = diff(z, wm.encoder(TensorDict(observation=obs, batch_size=[n]))["latent"])
        td = TensorDict(latent=z, action=action, batch_size=[n])
        rows["dynamics: next latent"] = diff(
            m.next(z, action, None), wm.dynamics(td.clone())["next", "latent"]
        )
        logits = m.reward(z, action, None)
        ours_logits = wm.reward_head(td.clone())["next", "reward_logits"]
        rows["reward: logits"] = diff(logits, ours_logits)
        rows["reward: decoded value"] = diff(
            off.math.two_hot_inv(logits, cfg),
            symlog_two_hot_decode(ours_logits, qs.vmin, qs.vmax, qs.num_bins),
        )
        rows["Q ensemble: logits of every head"] = diff(
            m.Q(z, action, None, "all"), qs(td.clone())["q_logits"].movedim(-2, 0)
        )
        for reduction, source, target in (
            ("min", "online", False),
            ("avg", "online", False),
            ("min", "target", True),
        ):
            perm = torch.randperm(cfg.num_q, generator=g)
            log = []
            with pinned_draws({}, [perm], log):
                a = m.Q(z, action, None, reduction, target=target)
            with pinned_draws({}, [perm], log):
                b = qs.reduce(td.clone(), reduction=reduction, source=source)["q_value"]
            rows[f"Q ensemble: {reduction} of the same pair, {source}"] = diff(a, b)
        eps = torch.randn(n, A, generator=g)
        log = []
        with pinned_draws({(n, A): eps}, [], log):
            act, info = m.pi(z, None)
        with pinned_draws({(n, A): eps}, [], log):
            out = pi(TensorDict(latent=z, batch_size=[n]))
        for key in ("action", "mean", "log_std", "entropy", "scaled_entropy"):
            rows[f"policy: {key} (same noise)"] = diff(act if key == "action" else info[key], out[key])
        # Train mode: dropout (p = 0.01, first layer of each Q) with the same mask on both sides.
        state = SimpleNamespace(masks={}, calls=[])
        keep = (torch.rand(n, cfg.mlp_dim, generator=g) >= cfg.dropout).float() / (1 - cfg.dropout)
        state.masks[(n, cfg.mlp_dim)] = keep
        pin_dropout(
            [m._Qs.module, m._detach_Qs.module, m._target_Qs.module, qs._q_template, qs._target_q_template],
            state,
        )
        m.train()
        qs.train()
        rows["Q ensemble: logits, train mode (same dropout masks)"] = diff(
            m.Q(z, action, None, "all"), qs(td.clone())["q_logits"].movedim(-2, 0)
        )
        assert len(state.calls) == 2, state.calls
    m.eval()
    ours.loss.train()
    return rows, state


def make_batch(cfg, g: torch.Generator, num_q: int):
    """A batch in both layouts, and the pinned draws of one update (for both layouts)."""
    H, B, A, M = cfg.horizon, cfg.batch_size, ACTION_DIM, cfg.mlp_dim
    obs = torch.randn(H + 1, B, OBS_DIM, generator=g)
    action = torch.rand(H, B, A, generator=g) * 2 - 1
    reward = torch.rand(H, B, 1, generator=g) * 2
    terminated = (torch.rand(H, B, 1, generator=g) < 0.05).float()  # exercises the (1 - terminated) mask
    official = (obs, action, reward, terminated, None)
    bt = lambda x: x.transpose(0, 1).contiguous()  # noqa: E731
    ours = TensorDict(
        {
            "observation": bt(obs[:-1]),
            "action": bt(action),
            "next": {"observation": bt(obs[1:]), "reward": bt(reward), "terminated": bt(terminated).bool()},
        },
        batch_size=[B, H],
    )
    eps_target = torch.randn(B, H, A, generator=g)  # policy noise at the next latents (TD targets)
    eps_actor = torch.randn(B, H + 1, A, generator=g)  # policy noise in the policy objective
    perms = [torch.randperm(num_q, generator=g), torch.randperm(num_q, generator=g)]
    keep_value = (torch.rand(B, H, M, generator=g) >= cfg.dropout).float() / (1 - cfg.dropout)
    keep_actor = (torch.rand(B, H + 1, M, generator=g) >= cfg.dropout).float() / (1 - cfg.dropout)
    draws_official = SimpleNamespace(
        noise={(H, B, A): bt(eps_target), (H + 1, B, A): bt(eps_actor)},
        masks={(H, B, M): bt(keep_value), (H + 1, B, M): bt(keep_actor)},
        perms=perms,
    )
    draws_ours = SimpleNamespace(
        noise={(B, H, A): eps_target, (B, H + 1, A): eps_actor},
        masks={(B, H, M): keep_value, (B, H + 1, M): keep_actor},
        perms=perms,
    )
    return official, ours, draws_official, draws_ours


class StubBuffer:
    """What the official ``update`` needs of its buffer: ``sample()`` in its layout."""

    def __init__(self, batch) -> None:
        self.batch = batch

    def sample(self):
        return self.batch


def _capture_steps(optimizers, store: dict) -> None:
    """Wrap each optimiser's ``step`` to keep the (clipped) gradients it steps with, by parameter id."""
    for opt in optimizers:
        step = opt.step

        def wrapped(*args, _step=step, _opt=opt, **kwargs):
            for group in _opt.param_groups:
                for p in group["params"]:
                    if p.grad is not None:
                        store[id(p)] = p.grad.detach().clone()
            return _step(*args, **kwargs)

        opt.step = wrapped


def compare_updates(cfg, agent, ours, pairs, state, seed: int, updates: int = 2) -> dict[str, Diff]:
    g = torch.Generator().manual_seed(seed)
    grads_official, grads_ours = {}, {}
    _capture_steps([agent.optim, agent.pi_optim], grads_official)
    _capture_steps([ours.stepper.optimizer_model, ours.stepper.optimizer_actor], grads_ours)
    rows = {}
    for k in range(updates):
        batch_official, batch_ours, draws_official, draws_ours = make_batch(cfg, g, cfg.num_q)
        log_official, log_ours = [], []
        state.masks, state.calls = draws_official.masks, []
        with pinned_draws(draws_official.noise, draws_official.perms, log_official):
            info = agent.update(StubBuffer(batch_official))
        calls_official = state.calls
        state.masks, state.calls = draws_ours.masks, []
        with pinned_draws(draws_ours.noise, draws_ours.perms, log_ours):
            out = ours.update(batch_ours)
        calls_ours = state.calls
        transpose = lambda key: (key[1], key[0], *key[2:])  # noqa: E731
        same_draws = [
            (kind, transpose(s) if kind == "randn_like" else s) for kind, s in log_official
        ] == log_ours
        same_masks = [transpose(s) for s in calls_official] == calls_ours
        if not (same_draws and same_masks):
            raise RuntimeError(
                f"random draws differ: {log_official} / {log_ours}; {calls_official} / {calls_ours}"
            )
        a = ours.loss
        tag = "update" if k == 0 else "2nd update"
        if k == 0:
            rows[f"{tag}: consistency loss"] = diff(
                info["consistency_loss"], out["loss_consistency"] / a.consistency_coef
            )
            rows[f"{tag}: reward loss"] = diff(info["reward_loss"], out["loss_reward"] / a.reward_coef)
            rows[f"{tag}: value loss"] = diff(info["value_loss"], out["loss_value"] / a.value_coef)
            rows[f"{tag}: total model loss"] = diff(info["total_loss"], out["loss_model"])
            rows[f"{tag}: policy loss"] = diff(info["pi_loss"], out["loss_actor"])
            rows[f"{tag}: policy entropy (mean)"] = diff(info["pi_entropy"], out["pi_entropy"])
            rows[f"{tag}: policy scaled entropy (mean)"] = diff(
                info["pi_scaled_entropy"], out["pi_scaled_entropy"]
            )
            rows[f"{tag}: model grad norm (before clip)"] = diff(info["grad_norm"], out["model_grad_norm"])
            rows[f"{tag}: policy grad norm (before clip)"] = diff(
                info["pi_grad_norm"], out["actor_grad_norm"]
            )
            for group in ("encoder", "dynamics", "reward", "Q ensemble", "policy"):
                d = Diff()
                for _, p, q in pairs[group]:
                    d.add(grads_official[id(p)], grads_ours[id(q)])
                rows[f"{tag}: gradients stepped with (clipped), {group}"] = d
        for group in ("encoder", "dynamics", "reward", "Q ensemble", "policy", "target Q"):
            d = Diff()
            for _, p, q in pairs[group]:
                d.add(p, q)
            rows[f"{tag}: parameters after the step, {group}"] = d
        rows[f"{tag}: RunningScale value"] = diff(agent.scale.value, a.scale.value)
        grads_official.clear()
        grads_ours.clear()
    rows["update: random draws (policy noise, Q pairs, dropout masks)"] = "same count, order and sizes"
    return rows


def compare_plans(agent, planner, seed: int) -> dict[str, Diff]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(OBS_DIM, generator=g)
    H, A = agent.cfg.horizon, ACTION_DIM

    def official(t0, eval_mode, prev=None, s=0):
        if prev is not None:
            agent._prev_mean.copy_(prev)
        torch.manual_seed(s)
        action = agent.act(obs, t0=t0, eval_mode=eval_mode)
        return action, agent._prev_mean.clone()

    def ours(t0, eval_mode, prev=None, s=0):
        td = TensorDict(
            observation=obs[None],
            is_init=torch.tensor([[t0]]),
            _tdmpc2_prev_mean=(torch.zeros(H, A) if prev is None else prev)[None].clone(),
            batch_size=[1],
        )
        torch.manual_seed(s)
        with set_exploration_type(ExplorationType.DETERMINISTIC if eval_mode else ExplorationType.RANDOM):
            planner(td)
        return td["action"][0], td["next", "_tdmpc2_prev_mean"][0]

    rows = {}
    a_off, mean_off = official(True, True, s=seed)
    a_ours, mean_ours = ours(True, True, s=seed)
    rows["plan (first step, eval): action"] = diff(a_off, a_ours)
    rows["plan (first step): warm-start mean, all horizon steps"] = diff(mean_off, mean_ours)
    noise = torch.where(a_off >= 0, -0.5, 0.5)  # keeps a + std * noise inside [-1, 1] for std <= 2
    with pinned_final_noise(noise):
        std_off = (official(True, False, s=seed)[0] - a_off) / noise
    with pinned_final_noise(noise):
        std_ours = (ours(True, False, s=seed)[0] - a_ours) / noise
    rows["plan (first step): std of the first action (from a pinned exploration noise)"] = diff(
        std_off, std_ours
    )
    rows["plan (first step, training): action with exploration noise"] = diff(
        official(True, False, s=seed + 1)[0], ours(True, False, s=seed + 1)[0]
    )
    a2_off, mean2_off = official(False, True, prev=mean_off, s=seed + 2)
    a2_ours, mean2_ours = ours(False, True, prev=mean_off, s=seed + 2)
    rows["plan (warm-started from that mean): action"] = diff(a2_off, a2_ours)
    rows["plan (warm-started): warm-start mean"] = diff(mean2_off, mean2_ours)
    return rows


def time_plans(agent, planner, repeats: int) -> dict[str, float]:
    """CPU seconds of one plan with exploration noise (first step of an episode), alternating the sides."""
    obs = torch.randn(OBS_DIM)
    td = TensorDict(observation=obs[None], is_init=torch.ones(1, 1, dtype=torch.bool), batch_size=[1])

    def official():
        agent.act(obs, t0=True, eval_mode=False)

    def ours():
        with set_exploration_type(ExplorationType.RANDOM):
            planner(td.clone())

    official()
    ours()
    cpu = {"official": [], "ours": []}
    wall = {"official": [], "ours": []}
    for _ in range(repeats):
        for name, fn in (("official", official), ("ours", ours)):
            c, w = time.process_time(), time.perf_counter()
            fn()
            cpu[name].append(time.process_time() - c)
            wall[name].append(time.perf_counter() - w)
    return {
        **{f"{k}_median": statistics.median(v) for k, v in cpu.items()},
        **{f"{k}_best": min(v) for k, v in cpu.items()},
        **{f"{k}_wall_median": statistics.median(v) for k, v in wall.items()},
    }


# --- rules ------------------------------------------------------------------------------------------------
CONFIG_FIELDS = {  # ours (agent.* / model.* / top level) -> official config.yaml key
    **{f"agent.{k}": k for k in (
        "horizon", "num_samples", "num_elites", "num_pi_trajs", "iterations", "min_std", "max_std", "temperature",
        "batch_size", "rho", "consistency_coef", "reward_coef", "value_coef", "entropy_coef", "lr", "enc_lr_scale",
        "grad_clip_norm", "tau", "discount_denom", "discount_min", "discount_max", "buffer_size")},
    **{f"model.{k}": k for k in (
        "latent_dim", "enc_dim", "num_enc_layers", "mlp_dim", "num_q", "simnorm_dim", "num_bins", "vmin", "vmax",
        "dropout", "log_std_min", "log_std_max")},
    "steps": "steps", "eval_every": "eval_freq", "eval_episodes": "eval_episodes", "seed": "seed",
}  # fmt: skip


def compare_config(off, sizes) -> list[tuple[str, str, str, str]]:
    mismatches, checked = [], 0
    top = TrainConfig(
        task=TaskConfig(name="walker-walk"), agent=AgentConfig(), model=ModelConfig(), logger=None
    )
    for size in sizes:
        cfg, _ = official_cfg(off, int(size[:-1]))
        _, ours = make_our_agent(size)
        for field, key in CONFIG_FIELDS.items():
            group, _, name = field.rpartition(".")
            value = getattr(getattr(ours, group) if group else top, name)
            checked += 1
            if not math.isclose(float(value), float(cfg.get(key)), rel_tol=1e-12):
                mismatches.append(f"{size} {field}={value} vs {key}={cfg.get(key)}")
    source = (off.root / "envs" / "dmcontrol.py").read_text()
    repeat_ok = "for _ in range(2):" in source and TaskConfig.action_repeat == 2
    length_ok = "Timeout(env, max_episode_steps=500)" in source and TaskConfig.episode_length == 500
    return [
        ("settings (agent, model sizes, steps, eval)", f"config.yaml + MODEL_SIZE, {checked} values",
         "AgentConfig, configs/model/*.yaml, TrainConfig", "same" if not mismatches else "; ".join(mismatches)),
        ("action repeat, episode length (agent steps)", "dmcontrol.py: 2 physics steps per action; Timeout 500",
         f"TaskConfig: {TaskConfig.action_repeat}, {TaskConfig.episode_length}",
         "same" if repeat_ok and length_ok else "DIFFERENT"),
    ]  # fmt: skip


def compare_rules(off) -> list[tuple[str, str, str, str]]:
    rows = []
    a = AgentConfig()
    lengths = (10, 25, 100, 250, 500, 1000, 5000)
    cfg, _ = official_cfg(off, 1)
    agent = make_official_agent(off, cfg)
    official = [agent._get_discount(L) for L in lengths]
    ours = [tdmpc2_discount(L, a.discount_denom, a.discount_min, a.discount_max) for L in lengths]
    rows.append((
        f"discount for episode lengths {', '.join(map(str, lengths))}", ", ".join(f"{x:.4g}" for x in official),
        ", ".join(f"{x:.4g}" for x in ours), "same (exact)" if official == ours else "DIFFERENT",
    ))  # fmt: skip
    rows.append((
        "discount used by planner and TD target (walker-walk)", f"{agent.discount}",
        f"{make_our_agent('1M')[0].planner.discount} (AgentConfig.discount=None: from task.episode_length)",
        "same" if agent.discount == make_our_agent("1M")[0].planner.discount else "DIFFERENT",
    ))  # fmt: skip
    dims = (6, 19, 20, 38)
    official, ours, torchrl_ours = [], [], []
    for dim in dims:
        cfg, _ = official_cfg(off, 1, action_dim=dim)
        official.append(make_official_agent(off, cfg).cfg.iterations)
        modules = make_tdmpc2_modules(
            observation_dim=OBS_DIM, action_dim=dim, latent_dim=16, enc_dim=16, mlp_dim=16, num_q=2
        )
        ours.append(BatchedTdMpc2Planner(*modules, iterations=a.iterations).iterations)
        torchrl_ours.append(make_our_agent("1M", optimized=False, action_dim=dim)[0].planner.iterations)
    rows.append((
        f"planning iterations for action dims {', '.join(map(str, dims))}", ", ".join(map(str, official)),
        f"{', '.join(map(str, ours))} (torchrl's planner: {', '.join(map(str, torchrl_ours))})",
        "same" if official == ours == torchrl_ours else "DIFFERENT",
    ))  # fmt: skip
    lengths = (100, 500, 1000)
    official, ours = [], []
    for L in lengths:
        cfg, _ = official_cfg(off, 1, episode_length=L)
        official.append(cfg.seed_steps)
        ours.append(our_seed_steps(SimpleNamespace(seed_steps=None, task=SimpleNamespace(episode_length=L))))
    rows.append((
        f"seed steps for episode lengths {', '.join(map(str, lengths))}", ", ".join(map(str, official)),
        ", ".join(map(str, ours)), "same" if official == ours else "DIFFERENT",
    ))  # fmt: skip
    cfg, _ = official_cfg(off, 1)
    model = make_official_agent(off, cfg).model
    wm = make_our_agent("1M")[0].loss.world_model
    rows.append((
        "termination head (DMControl)", f"episodic={cfg.episodic}: _termination={model._termination}",
        f"done_head={getattr(wm, 'done_head', None)}",
        "same for DMControl (never terminates); the official episodic=true head has no torchrl counterpart",
    ))  # fmt: skip
    rows.append((
        "multi-task embedding (single task)", f"multitask={cfg.multitask}, task_dim={cfg.task_dim}", "none",
        "same for one task",
    ))  # fmt: skip
    return rows


def trace_official_loop(off, episode_length: int, extra: int) -> dict:
    """Run the official OnlineTrainer on the fake env with a recording agent and the official Buffer."""
    cfg, env = official_cfg(
        off,
        1,
        episode_length=episode_length,
        batch_size=8,
        eval_episodes=1,
        eval_freq=10**9,
        save_video=False,
    )
    cfg.steps = cfg.seed_steps + extra
    with contextlib.redirect_stdout(io.StringIO()):
        buffer = off.buffer.Buffer(cfg)
    rec = SimpleNamespace(acts=[], updates=[], batch=None, shares={})

    class Agent:
        model = "recording agent"

        def act(self, obs, t0=False, eval_mode=False, task=None):
            if not eval_mode:
                rec.acts.append(trainer._step)
            return torch.zeros(ACTION_DIM)

        def update(self, buf):
            rec.updates.append((trainer._step, len(buf._buffer) - buf.num_eps))
            if rec.batch is None:
                rec.batch = buf.sample()
            into = trainer._step + 1 - trainer.cfg.seed_steps  # transitions into the episode after the burst
            if into in PROBES:
                horizon = trainer.cfg.horizon
                slices = torch.cat(
                    [buf._buffer.sample()["episode"].view(-1, horizon + 1)[:, 0] for _ in range(200)]
                )
                rec.shares[into] = (float((slices == buf.num_eps - 1).float().mean()), 1 / buf.num_eps)
            return {}

    logger = SimpleNamespace(log=lambda *args, **kwargs: None, finish=lambda *args: None, video=None)
    with contextlib.redirect_stdout(io.StringIO()):
        trainer = off.online.OnlineTrainer(cfg=cfg, env=env, agent=Agent(), buffer=buffer, logger=logger)
        trainer.train()
    obs, action, reward, _, _ = rec.batch
    A = ACTION_DIM
    layout_ok = bool((obs[1:, :, :A] == action).all() and (obs[1:, :, A : A + 1] == reward).all())
    # At the official step s, steps 0..s have been collected (s + 1 transitions).
    updates = [(s + 1, stored) for s, stored in rec.updates]
    return {
        "seed_steps": cfg.seed_steps, "first_act": rec.acts[0], "updates": updates, "layout": layout_ok,
        "shares": rec.shares,
    }  # fmt: skip


def trace_our_loop(episode_length: int, extra: int) -> dict:
    """Run our OnlineTrainer on walker-walk (tiny networks) with a recording update."""
    from torchrl_sileo.agents.trainer import OnlineTrainer
    from torchrl_sileo.config import LoggerConfig

    with tempfile.TemporaryDirectory() as run_dir:
        cfg = TrainConfig(
            task=TaskConfig(name="walker-walk", episode_length=episode_length),
            agent=AgentConfig(batch_size=8, num_samples=16, num_elites=4, num_pi_trajs=2, iterations=1),
            model=ModelConfig(latent_dim=16, enc_dim=16, mlp_dim=16, num_q=2),
            logger=LoggerConfig(backend="none"),
            eval_every=0, eval_at_start=False, checkpoint_every=0, run_dir=run_dir, num_threads=1, progress=False,
        )  # fmt: skip
        cfg.steps = our_seed_steps(cfg) + extra
        trainer = OnlineTrainer(cfg)
        rec = SimpleNamespace(plans=[], probes=0, updates=[], shares={})

        def update(batch):
            rec.updates.append((trainer.step, len(trainer.buffer)))
            into = trainer.step - trainer.seed_steps
            if into in PROBES:
                buf = trainer.buffer
                newest = buf[:]["episode"].max()
                slices = torch.cat([buf.sample()["episode"][:, 0] for _ in range(200)])
                starts = torch.bincount(buf[:]["episode"]).clamp_min(cfg.agent.horizon - 1) - (
                    cfg.agent.horizon - 1
                )
                rec.shares[into] = (
                    float((slices == newest).float().mean()),
                    float(starts[-1] / starts.sum()),
                )
            return {}

        def plan_hook(module, args):
            # The collector runs the policy once when it is built, to read its outputs; that action is not used.
            if any(frame.function == "_maybe_make_final_rollout" for frame in inspect.stack()):
                rec.probes += 1
            else:
                rec.plans.append(trainer.step)

        trainer.agent.update = update
        trainer.agent.planner.register_forward_pre_hook(plan_hook)
        trainer.train()
        seed = trainer.seed_steps
    return {"seed_steps": seed, "first_act": rec.plans[0], "updates": rec.updates, "shares": rec.shares,
            "probes": rec.probes}  # fmt: skip


def _portable(argv: list[str]) -> list[str]:
    """The command-line arguments as a user would type them: the checkout as ``path/to/tdmpc2``, no ``--out``."""
    out, skip = [], False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
        elif arg in ("--tdmpc2", "--out"):
            out += ["--tdmpc2", "path/to/tdmpc2"] if arg == "--tdmpc2" else []
            skip = i + 1 < len(argv)
        elif arg.startswith(("--tdmpc2=", "--out=")):
            out += ["--tdmpc2", "path/to/tdmpc2"] if arg.startswith("--tdmpc2=") else []
        else:
            out.append(arg)
    return out


def _whole(trace: dict) -> bool:
    """Whether the newest stored episode held its share of the slice starts at every probe (whole episodes:
    about 1 / episodes stored) rather than the few starts of a running one."""
    return all(start > 0.05 for _, start in trace["shares"].values())


def loop_rows(official: dict, ours: dict) -> list[tuple[str, str, str, str]]:
    def burst(trace):  # updates: (transitions collected, transitions stored) at each update
        first = trace["updates"][0][0]
        in_burst = [u for u in trace["updates"] if u[0] == first]
        after = [u for u in trace["updates"] if u[0] > first]
        per_step = sorted({sum(1 for u in after if u[0] == s) for s in {u[0] for u in after}})
        lag = [collected - stored for collected, stored in after]
        return first, len(in_burst), in_burst[0][1], per_step, lag

    o, w = burst(official), burst(ours)
    L = official["L"]
    return [
        (f"random steps before the first planned action (seed steps {official['seed_steps']}, episode {L})",
         f"{official['first_act']} (steps 0..{official['first_act'] - 1})",
         f"{ours['first_act']} (+{ours['probes']} plan when the collector is built, action unused)",
         "explained: official plans from step seed_steps + 1 (`_step > seed_steps`), one random step more"),
        ("pre-training burst: updates, after how many env steps", f"{o[1]} after {o[0]}", f"{w[1]} after {w[0]}",
         "same number (seed_steps); official after one more (random) step" if o[1] == w[1] else "DIFFERENT"),
        ("replay buffer at the burst: transitions stored", f"{o[2]} (whole episodes only)", f"{w[2]}",
         "same" if o[2] == w[2] else "DIFFERENT"),
        (f"share of sampled slices from the newest stored episode, {' / '.join(map(str, PROBES))} transitions "
         "into the episode after the burst (in brackets: its share of the slice starts)",
         " / ".join(f"{100 * official['shares'][k][0]:.1f} %" for k in PROBES) + " ("
         + " / ".join(f"{100 * official['shares'][k][1]:.1f} %" for k in PROBES) + ": a whole episode)",
         " / ".join(f"{100 * ours['shares'][k][0]:.1f} %" for k in PROBES) + " ("
         + " / ".join(f"{100 * ours['shares'][k][1]:.1f} %" for k in PROBES)
         + (": a whole episode)" if _whole(ours) else ": the running episode)"),
         "same (whole episodes: slices uniform over the stored transitions)" if _whole(ours) and _whole(official)
         else "DIFFERENCE: SliceSampler draws trajectories uniformly, so ours oversamples the running episode"),
        ("updates per agent step after the burst", ", ".join(map(str, o[3])), ", ".join(map(str, w[3])),
         "same" if o[3] == w[3] else "DIFFERENT"),
        ("transitions collected but not yet in the buffer, after the burst (min / mean / max)",
         f"{min(o[4])} / {statistics.mean(o[4]):.1f} / {max(o[4])}",
         f"{min(w[4])} / {statistics.mean(w[4]):.1f} / {max(w[4])}",
         "same up to the official's extra random step (both store an episode when it ends)"
         if abs(statistics.mean(o[4]) - statistics.mean(w[4])) <= 1 and abs(max(o[4]) - max(w[4])) <= 1
         else "DIFFERENCE: ours stores transitions at other times than the official buffer"),
        ("batch layout: action[t], reward[t] go with obs[t] -> obs[t+1]",
         "obs [H+1, B], action/reward [H, B] (action[1:] of the episode)" + (" - checked" if official["layout"] else
                                                                                " - MISMATCH"),
         "observation/action/next [B, H] (torchrl transitions)", "same transitions, transposed"),
    ]  # fmt: skip


# --- report -----------------------------------------------------------------------------------------------
def verdict(diffs: list[Diff]) -> str:
    return "pass" if all(d.rel <= TOL for d in diffs) else "FAIL"


def fmt(x: float) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def machine() -> str:
    return (
        f"{machine_description()['cpu']}, {os.cpu_count()} cores (1 torch thread), Python {platform.python_version()}, torch "
        f"{torch.__version__}, torchrl {torchrl.__version__}, tensordict {tensordict.__version__}; load "
        f"average {os.getloadavg()[0]:.1f} at the start (the machine is shared)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--tdmpc2",
        type=Path,
        default=os.environ.get("TDMPC2_OFFICIAL"),
        help="checkout of nicklashansen/tdmpc2 at e9f5932 (default: $TDMPC2_OFFICIAL)",
    )
    parser.add_argument("--sizes", nargs="+", default=["1M", "5M"], choices=["1M", "5M"])
    parser.add_argument("--repeats", type=int, default=7, help="timed plans per side and size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-loop", action="store_true", help="skip the training-loop traces")
    parser.add_argument(
        "--out", type=Path, default=None, help=f"the report (default: {OUT.relative_to(REPO)})"
    )
    args = parse_args(parser, {"sizes": ["1M"], "repeats": 1, "no_loop": True})
    if args.tdmpc2 is None:
        raise SystemExit(NO_CHECKOUT)
    args.out = args.out or (quick_dir() / OUT.name if args.quick else OUT)
    torch.set_num_threads(1)
    commit = check_commit(args.tdmpc2.resolve())
    subject = subprocess.run(
        ["git", "-C", str(args.tdmpc2), "log", "-1", "--format=%s (%cs)"], capture_output=True, text=True
    ).stdout.strip()
    off = load_official(args.tdmpc2.resolve())
    started, host = datetime.datetime.now(datetime.timezone.utc), machine()

    numeric: dict[str, dict[str, Diff | str]] = {}
    variants: dict[str, dict[str, float]] = {}
    timings: dict[str, dict[str, float]] = {}
    inits: dict[str, tuple[bool, float]] = {}
    for size in args.sizes:
        for optimized in (True, False):
            torch.manual_seed(args.seed)
            cfg, _ = official_cfg(off, int(size[:-1]))
            agent = make_official_agent(off, cfg)
            ours, _ = make_our_agent(size, optimized=optimized)
            if optimized:
                inits[size] = init_summary(agent, ours)
            pairs = randomize_and_copy(agent, ours, args.seed + 1)
            rows, state = compare_forward(off, cfg, agent, ours, args.seed + 2)
            rows.update(compare_plans(agent, ours.planner, args.seed + 3))
            rows.update(compare_updates(cfg, agent, ours, pairs, state, args.seed + 4))
            if optimized:
                for name, d in rows.items():
                    numeric.setdefault(name, {})[size] = d
                timings[size] = time_plans(agent, ours.planner, args.repeats)
            else:
                variants[size] = {
                    section: max((d.rel for n, d in rows.items() if n.startswith(prefix) and isinstance(d, Diff)),
                                 default=0.0)
                    for section, prefix in (("networks", ("encoder", "dynamics", "reward", "Q ", "policy")),
                                            ("plan", ("plan",)), ("update", ("update",)), ("2nd update", ("2nd",)))
                }  # fmt: skip
            print(f"{size} {'ours' if optimized else 'torchrl as is'}: done", flush=True)

    rules = compare_config(off, args.sizes) + compare_rules(off)
    rules.append((
        "initialisation (fresh, before the weights are drawn)",
        "trunc-normal(0.02) Linear weights, zero biases, zero reward/Q output weights, LN 1/0",
        "torchrl's factories: the same",
        "same zero/one tensors; Linear weight std within "
        + ", ".join(f"{100 * inits[s][1]:.1f} % ({s})" for s in args.sizes) + " (sampling)"
        if all(inits[s][0] for s in args.sizes) else "DIFFERENT",
    ))  # fmt: skip
    if not args.no_loop:
        L, extra = 100, 150
        official = trace_official_loop(off, L, extra)
        official["L"] = L
        ours = trace_our_loop(L, extra)
        rules += loop_rows(official, ours)
    rules.append((
        "torch.compile / CUDA graphs", "config.yaml compile: true (GPU: _update and _plan compiled)",
        "eager (the plan's rollout compiles with the opt-in `TdMpc2Agent(compile=True)`)", "explained: speed only; compile=false here (the official CPU path)",
    ))  # fmt: skip

    command = "PYTHONPATH=. python " + " ".join(["benchmarks/fidelity_official.py", *_portable(sys.argv[1:])])
    lines = [
        "# Fidelity: torchrl-sileo's TD-MPC2 against the official implementation",
        "",
        "Compares the official TD-MPC2 (world model, agent, update, planner, config rules and training loop) with "
        "ours (`torchrl_sileo.agents.registry.build_tdmpc2` from our config: `BatchedTdMpc2Planner`, "
        "`SampledPairTdMpc2Loss`, `FastMish` on torchrl 0.15's TD-MPC2), walker-walk-sized (observation 24, "
        "action 6), with the same weights (drawn at a larger scale than TD-MPC2's init, whose zero output "
        "layers make every value tie) and the same inputs and random draws. Official code patched in memory "
        "for the CPU (`'cuda:0'` -> `'cpu'`, Adam `capturable=False`, no `WorldModel.to`), `compile=false`.",
        "",
        f"- Command: `{command}`",
        f"- Machine: {host}",
        f"- Date: {started:%Y-%m-%d %H:%M} UTC",
        f"- Official: nicklashansen/tdmpc2 @ `{commit}`, {subject}",
        f"- Differences: abs = max |ours - official|, rel = abs / max |official| (over the tensors of a row); "
        f"pass at rel <= {TOL:g} in float32.",
        "- Random draws: the update's policy noise, Q pairs and dropout masks are pinned (the same tensors on "
        "both sides, transposed between the official time-major and our batch-major layout; one mask shared "
        "by the Q heads); plans use the same seed (both take the same draws in the same order and sizes); the "
        "std is recovered from a pinned exploration noise. Each update also checks that both sides asked for "
        "the same draws.",
        "",
        "## Networks, update and plan",
        "",
        "| quantity | " + " | ".join(f"{s} abs | {s} rel" for s in args.sizes) + " | result |",
        "|---|" + "---|---|" * len(args.sizes) + "---|",
    ]
    for name, per_size in numeric.items():
        cells = [per_size[s] for s in args.sizes]
        if isinstance(cells[0], str):
            lines.append(f"| {name} | " + "".join(f"{c} |  | " for c in cells) + "pass |")
            continue
        lines.append(
            f"| {name} | "
            + " | ".join(f"{fmt(d.abs)} | {fmt(d.rel)}" for d in cells)
            + f" | {verdict(cells)} |"
        )
    lines += [
        "",
        "torchrl's classes as they are (`agent.optimized=false`: `TdMpc2Planner`, `TdMpc2Loss`, `nn.Mish`), "
        "largest rel per section:",
        "",
        "| section | " + " | ".join(args.sizes) + " |",
        "|---|" + "---|" * len(args.sizes),
    ]
    for section in ("networks", "plan", "update", "2nd update"):
        lines.append(f"| {section} | " + " | ".join(fmt(variants[s][section]) for s in args.sizes) + " |")
    lines += [
        "",
        "## Rules and settings",
        "",
        "| quantity | official | ours | result |",
        "|---|---|---|---|",
        *(f"| {q} | {o} | {w} | {r} |" for q, o, w, r in rules),
        "",
        f"## Timing: one plan (`act`, exploration on, first step), 1 env, CPU seconds, {args.repeats} alternating "
        "repeats",
        "",
        "| model | official median (best) | ours median (best) | official / ours |",
        "|---|---|---|---|",
    ]
    for size in args.sizes:
        t = timings[size]
        lines.append(
            f"| {size} | {t['official_median']:.3f} ({t['official_best']:.3f}) | {t['ours_median']:.3f} "
            f"({t['ours_best']:.3f}) | {t['official_median'] / t['ours_median']:.2f}x |"
        )
    lines += [
        "",
        "An earlier measurement (the same kind of machine, another load): official 0.41 s (1M) and 0.89 s (5M), ours "
        "0.27 s and 0.62 s (1.52x, 1.44x).",
    ]
    if not args.no_loop:
        share = {k: ours["shares"][k] for k in PROBES}
        k0 = PROBES[0]
        lines += ["", "## Differences found", ""]
        if not _whole(ours):
            lines += [
                "- Replay buffer: ours received transitions at every step (`buffer_store=step`). torchrl's "
                "`SliceSampler` draws a trajectory uniformly, then a start in it, so the running episode gets as "
                f"many slices as a whole stored one: {k0} transitions into an episode it got "
                f"{100 * share[k0][0]:.1f} % of the slices for {100 * share[k0][1]:.1f} % of the slice starts "
                f"({share[k0][0] / share[k0][1]:.0f}x). The official buffer holds whole episodes only "
                "(`buffer_store=episode`, the default).",
            ]
        lines += [
            "- Seeding: the official agent acts randomly for steps 0..seed_steps (`_step > seed_steps` plans), "
            "one step more than ours, and bursts after seed_steps + 1 steps (the last one not yet stored). "
            "Same number of updates and the same stored data at the burst; fix if wanted: "
            "`init_random_frames = seed_steps + 1` and the burst after that step.",
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
