"""`make demo`: what SILEO does, on walker-walk, in a few CPU minutes: one table and one figure.

1. **Rotations against "no change".** ``num_primitives`` fixed random primitive actions are executed, one drawn
   per step, for ``episodes`` episodes; a :class:`~torchrl_sileo.RotationWorldModel` fits one rotation per
   primitive (Wahba's problem, the library's defaults) on all but ``held_out_episodes`` of them. On the held-out
   episodes it predicts 1 to ``horizon_steps`` steps ahead, open loop, against predicting no change and a
   per-primitive least-squares affine map (a more flexible model, the paper's assumption tested: actions are
   near-rotations), and against rotations over a learned sphere (``latent_steps`` Adam steps of an encoder,
   a decoder and generators ``exp(G_k)``, :mod:`torchrl_sileo.latent`). Composite skills of two primitives are
   predicted by the product of their rotations.
2. **A planner that uses the model.** A reward model fitted to the same transitions (a
   :class:`~torchrl_sileo.QuadraticRewardModel`: ridge regression on the next observation) and the rotations drive the :class:`~torchrl_sileo.DiscreteMPPIPlanner` in the real
   environment; its return is compared, on the same episodes, with the same skills chosen uniformly at random
   and with random continuous actions.
   The planner then acts for ``online_episodes`` more episodes, its rotations and reward model refitted with
   what it saw after each one.
3. **Learning.** The learning curve of the TD-MPC2 agent that SILEO builds on, on this task: the evaluations of
   the recorded run ``curve`` (committed in the repository, with the command that produced it), against the
   return of random actions on episodes of the same length, measured here.

A planted check runs first: a world whose primitives *are* rotations, where the fitted model must beat no
change. Prints the table and writes ``demo.png`` (and ``demo.txt``) to the hydra run directory::

    python recipes/demo.py                       # about 3 minutes on 2 CPU cores
    python recipes/demo.py episodes=20 online_episodes=10
    python recipes/demo.py --config-name demo_quick  # every step at tiny sizes, seconds (the tests run it)
"""

from __future__ import annotations

import csv
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_sileo import (  # noqa: E402
    DiscreteMPPIPlanner,
    QuadraticRewardModel,
    RotationWorldModel,
    SkillLibrary,
    SkillPruner,
    UniformSkillPlanner,
    prediction_error,
)
from torchrl_sileo.envs import make_batched_env  # noqa: E402
from torchrl_sileo.latent import (  # noqa: E402
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
)
from torchrl_sileo.plotting import plot_demo  # noqa: E402
from torchrl_sileo.skills import primitive_transitions  # noqa: E402

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    task: str = "walker-walk"
    seed: int = 0
    num_primitives: int = 8
    episodes: int = 10
    held_out_episodes: int = 2
    episode_length: int = 250
    horizon_steps: int = 5
    eval_episodes: int = 4
    online_episodes: int = 4
    planner_samples: int = 64
    planner_iterations: int = 3
    min_transitions: int | None = None  # the rotations' usability rule (None: the library's 2 d)
    latent_steps: int = 400  # Adam steps of the rotations over a learned sphere (0: no latent row)
    latent_sphere_dim: int = 64  # size of the learned sphere's points
    curve: str = "benchmarks/fidelity/walker-walk-1M-seed1"
    curve_episode_length: int = 500
    num_threads: int = 1


ConfigStore.instance().store(name="demo_schema", node=DemoConfig)
ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = str(ROOT / "configs")


def validate(cfg: DemoConfig) -> None:
    """Raise a ``ValueError`` naming the first setting out of range, before anything runs."""
    for name in ("num_primitives", "episodes", "episode_length", "horizon_steps", "eval_episodes",
                 "planner_samples", "planner_iterations", "num_threads"):  # fmt: skip
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be a positive integer, got {getattr(cfg, name)!r}.")
    if not 0 < cfg.held_out_episodes < cfg.episodes:
        raise ValueError(
            f"held_out_episodes must lie in (0, episodes={cfg.episodes}), got {cfg.held_out_episodes}."
        )
    if cfg.online_episodes < 0:
        raise ValueError(f"online_episodes must be >= 0, got {cfg.online_episodes}.")
    if cfg.latent_steps < 0:
        raise ValueError(f"latent_steps must be >= 0, got {cfg.latent_steps}.")
    if cfg.latent_sphere_dim < 2:
        raise ValueError(f"latent_sphere_dim must be >= 2, got {cfg.latent_sphere_dim}.")


def skill_env(cfg: DemoConfig, library: SkillLibrary, episodes: int, primer=None):
    """``episodes`` walker envs stepped together, whose action is a skill of ``library`` (SkillPruner)."""
    env = make_batched_env(
        cfg.task, episodes, parallel=False, episode_length=cfg.episode_length, primer=primer
    )
    return TransformedEnv(env, SkillPruner(library))


def run_episodes(env, policy, seed: int, steps: int) -> TensorDict:
    """One episode of ``steps`` skills in each env of ``env`` from the env seed ``seed``; ``policy=None`` draws
    uniformly random skills."""
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy, break_when_any_done=True)


def transitions(rollout: TensorDict) -> TensorDict:
    """The primitive transitions of a skill rollout (observation, next observation, reward, done), each
    labelled at ``"skill"`` with the primitive it executed."""
    return primitive_transitions(rollout)


def fit_affine(x: torch.Tensor, y: torch.Tensor, skill: torch.Tensor, k: int) -> torch.Tensor:
    """Per-skill least-squares affine maps ``y ~ [x, 1] W_a`` in normalised space: ``(k, d + 1, d)``."""
    ones = torch.ones_like(x[:, :1])
    return torch.stack([torch.linalg.lstsq(torch.cat([x, ones], 1)[skill == a], y[skill == a]).solution
                        for a in range(k)])  # fmt: skip


def fit_latent(cfg: DemoConfig, train: TensorDict, generator: torch.Generator) -> RotationWorldModel:
    """Rotations over a learned sphere, ``exp(G_k)`` trained end to end with the encoder and decoder on slices of
    5 consecutive steps of the training episodes (:mod:`torchrl_sileo.latent`)."""
    horizon = min(5, train.shape[1])
    keys = ("observation", "skill", ("next", "observation"))
    slices = torch.stack(
        [train[:, t : t + horizon].select(*keys) for t in range(train.shape[1] - horizon + 1)], 1
    )
    slices = slices.reshape(-1, horizon)
    n, k = cfg.latent_sphere_dim, cfg.num_primitives
    model = RotationWorldModel(
        24, k, embedding=LearnedSphereEmbedding(24, n), primitives=GeneratorRotations(k, n)
    )
    model.embedding.fit(slices["observation"])
    LatentModelTrainer(LatentRotationLoss(model)).train(
        lambda: slices[torch.randint(len(slices), (256,), generator=generator)],
        cfg.latent_steps,
        progress=True,
    )
    return model


def planted_check(cfg: DemoConfig, generator: torch.Generator) -> tuple[float, float]:
    """Rotation vs no change, held out, in a world whose primitives are rotations near the identity."""
    d, k = 24, cfg.num_primitives
    truth = RotationWorldModel(d, max_skills=k, normalization="none")
    for a in range(k):
        skew = torch.randn(d + 1, d + 1, generator=generator)
        truth.set_rotation(a, torch.linalg.matrix_exp(0.3 * (skew - skew.mT) / (skew - skew.mT).norm()))
    x = torch.randn(4000, d, generator=generator)
    skill = torch.randint(k, (4000,), generator=generator)
    data = truth.transitions_batch(
        x, skill, truth.predict(x, skill) + 0.05 * torch.randn(4000, d, generator=generator)
    )
    model = RotationWorldModel(d, max_skills=k, normalization="none")
    model.observe(data[:3000])
    model.solve()
    held = data[3000:].unsqueeze(0)
    return float(prediction_error(model, held, 1)), float(prediction_error(model, held, 1, baseline=True))


@hydra.main(config_path=CONFIG_DIR, config_name="demo", version_base="1.3")
def main(cfg: DemoConfig) -> None:
    cfg = OmegaConf.to_object(cfg)
    validate(cfg)
    torch.set_num_threads(cfg.num_threads)
    out = Path(HydraConfig.get().runtime.output_dir)
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    planted = planted_check(cfg, generator)

    # 1. collect random-primitive episodes, fit the rotations (and the affine baseline) on the training ones
    library = SkillLibrary(6, max_skills=cfg.num_primitives + 2)
    for _ in range(cfg.num_primitives):
        library.add_primitive(torch.rand(6, generator=generator) * 2 - 1, step=0)
    env = skill_env(cfg, library, cfg.episodes)
    rollout = run_episodes(env, None, cfg.seed, cfg.episode_length)  # (episodes, T): a random skill per step
    env.close()
    train = rollout[: -cfg.held_out_episodes]
    test = rollout[-cfg.held_out_episodes :]
    train_data = transitions(train)
    model = RotationWorldModel(
        24, library=library, normalization="fixed", min_transitions=cfg.min_transitions
    )
    model.fit_normalization(train_data["observation"])
    model.observe(train_data)
    model.solve()
    # composites: two primitives each, predicted by the product of their rotations
    pairs = [(0, 1), (2, 3)]
    composites = [library.add_composite(a, b, step=0) for a, b in pairs]
    z = model.embedding
    norm = lambda x: (x - z.loc) / z.scale  # noqa: E731
    affine = fit_affine(
        norm(train_data["observation"]),
        norm(train_data["next", "observation"]),
        train_data["skill"],
        cfg.num_primitives,
    )

    def affine_step(x, skill):
        return (torch.cat([norm(x), torch.ones_like(x[..., :1])], -1).unsqueeze(-2) @ affine[skill]).squeeze(
            -2
        ) * z.scale + z.loc

    held = test.select("observation", "skill", ("next", "observation"), ("next", "done"))
    errors = {"rotation": [], "no change": [], "affine": []}
    for h in range(1, cfg.horizon_steps + 1):
        errors["rotation"].append(float(prediction_error(model, held, h)))
        errors["no change"].append(float(prediction_error(model, held, h, baseline=True)))
        errors["affine"].append(_affine_error(affine_step, held, h))
    composite = _composite_errors(model, held, pairs, composites)
    if cfg.latent_steps:  # its own random draws: the rest of the demo runs as without it
        with torch.random.fork_rng():
            torch.manual_seed(cfg.seed)
            latent = fit_latent(cfg, train, torch.Generator().manual_seed(cfg.seed))
        errors["latent rotation"] = [
            float(prediction_error(latent, held, h)) for h in range(1, cfg.horizon_steps + 1)
        ]

    # 2. plan with the rotations and a reward model fitted on the same transitions, against random skills
    reward = QuadraticRewardModel(24).fit(train_data)
    r2 = float(reward.r_squared(transitions(test)))
    planner = DiscreteMPPIPlanner(model, reward, horizon=3, num_samples=cfg.planner_samples, num_elites=8,
                                  iterations=cfg.planner_iterations)  # fmt: skip
    uniform = UniformSkillPlanner(model)
    eval_seed = cfg.seed + 1000
    returns = {}
    for name, policy in tqdm((("planner", planner), ("random skills", uniform)), desc="evaluating"):
        env = skill_env(cfg, library, cfg.eval_episodes, primer=planner.make_tensordict_primer())
        returns[name] = run_episodes(env, policy, eval_seed, cfg.episode_length)["next", "reward"].sum((1, 2))
        env.close()
    base = make_batched_env(cfg.task, cfg.eval_episodes, parallel=False, episode_length=cfg.episode_length)
    base.set_seed(eval_seed)
    returns["random actions"] = base.rollout(cfg.episode_length, break_when_any_done=False)[
        "next", "reward"
    ].sum((1, 2))
    base.close()

    # ... and online: act with the planner, refit rotations and reward model after each episode
    online = []
    data = train_data
    env = skill_env(cfg, library, 1, primer=planner.make_tensordict_primer())
    for episode in tqdm(range(cfg.online_episodes), desc="online episodes"):
        rollout = run_episodes(env, planner, eval_seed + 100 + episode, cfg.episode_length)
        online.append(float(rollout["next", "reward"].sum()))
        new = transitions(rollout)
        model.observe(new.select("observation", "skill", ("next", "observation")))
        model.solve()
        data = torch.cat([data, new.select(*data.keys(True, True))])
        reward.fit(data)
    env.close()
    if online:
        returns["planner, refitted online"] = torch.tensor(online)

    # 3. the recorded learning curve, against random actions on episodes of its length
    curve = _read_curve(ROOT / cfg.curve / "eval.csv")
    base = make_batched_env(
        cfg.task, cfg.eval_episodes, parallel=False, episode_length=cfg.curve_episode_length
    )
    base.set_seed(eval_seed)
    random_level = float(
        base.rollout(cfg.curve_episode_length, break_when_any_done=False)["next", "reward"].sum((1, 2)).mean()
    )
    base.close()

    lines = _table(cfg, planted, errors, composite, r2, returns, curve, random_level)
    print("\n".join(lines))
    (out / "demo.txt").write_text("\n".join(lines) + "\n")
    plot_demo(
        errors, composite, {k: v.tolist() for k, v in returns.items()}, curve, out / "demo.png",
        random_level=random_level, curve_label=f"TD-MPC2 1M, recorded run ({cfg.curve})",
        caption=f"{cfg.task}: {cfg.num_primitives} random primitives, {len(train_data)} training transitions",
    )  # fmt: skip
    log.info("wrote %s", out / "demo.png")


def _read_curve(path: Path) -> list[dict[str, float]]:
    """The evaluations of a recorded run (its eval.csv), or none when it is not there."""
    if not path.exists():
        log.warning("no recorded learning curve at %s: panel 3 shows only the random level", path)
        return []
    with path.open() as f:
        return [{"step": float(r["step"]), "reward": float(r["reward"])} for r in csv.DictReader(f)]


def _affine_error(step, held: TensorDict, horizon: int) -> float:
    """:func:`prediction_error`'s windows, chained through the affine maps."""
    obs, nxt, skill = held["observation"], held["next", "observation"], held["skill"]
    done = held["next", "done"].reshape(skill.shape)
    starts = skill.shape[-1] - horizon + 1
    state, broken = obs[..., :starts, :], torch.zeros_like(done[..., :starts])
    for h in range(horizon):
        state = step(state, skill[..., h : h + starts])
        if h < horizon - 1:
            broken |= done[..., h : h + starts]
    error = (state - nxt[..., horizon - 1 : horizon - 1 + starts, :]).norm(dim=-1)
    return float((error * ~broken).sum() / (~broken).sum())


def _composite_errors(model, held: TensorDict, pairs, composites) -> dict[str, float]:
    """2-step error of the windows that executed a composite's two primitives: by the composite (one product),
    by the two primitives chained, and by no change."""
    skill, done = held["skill"], held["next", "done"].reshape(held["skill"].shape)
    obs, nxt = held["observation"], held["next", "observation"]
    out = {"composite (product)": [], "primitives chained": [], "no change": []}
    for (a, b), c in zip(pairs, composites, strict=True):
        hit = (skill[..., :-1] == a) & (skill[..., 1:] == b) & ~done[..., :-1]
        start, goal = obs[..., :-1, :][hit], nxt[..., 1:, :][hit]
        if start.shape[0] == 0:
            continue
        out["composite (product)"].append(
            (model.predict(start, torch.full(start.shape[:1], c)) - goal).norm(dim=-1)
        )
        chained = model.predict(
            model.predict(start, torch.full(start.shape[:1], a)), torch.full(start.shape[:1], b)
        )
        out["primitives chained"].append((chained - goal).norm(dim=-1))
        out["no change"].append((start - goal).norm(dim=-1))
    return {k: float(torch.cat(v).mean()) if v else math.nan for k, v in out.items()}


def _table(cfg, planted, errors, composite, r2, returns, curve, random_level) -> list[str]:
    ratio = [r / n for r, n in zip(errors["rotation"], errors["no change"], strict=True)]
    affine = [a / n for a, n in zip(errors["affine"], errors["no change"], strict=True)]
    lines = [
        f"SILEO demo: {cfg.task}, {cfg.num_primitives} random primitives, {cfg.episodes - cfg.held_out_episodes} "
        f"training / {cfg.held_out_episodes} held-out episodes of {cfg.episode_length} steps",
        "",
        f"planted rotation world (primitives are rotations): held-out 1-step error, rotation {planted[0]:.3f} vs "
        f"no change {planted[1]:.3f}",
        "",
        "held-out prediction error over no change (mean L2, open loop; < 1: better than predicting no change)",
        f"{'steps ahead':<28}" + "".join(f"{h:>8}" for h in range(1, cfg.horizon_steps + 1)),
        f"{'rotation (one per skill)':<28}" + "".join(f"{v:>8.3f}" for v in ratio),
        f"{'affine (one per skill)':<28}" + "".join(f"{v:>8.3f}" for v in affine),
        *(
            [
                f"{'latent rotation (learned)':<28}"
                + "".join(
                    f"{r / n:>8.3f}"
                    for r, n in zip(errors["latent rotation"], errors["no change"], strict=True)
                )
            ]
            if "latent rotation" in errors
            else []
        ),  # fmt: skip
        "",
        "2-step windows that executed a composite's primitives (mean L2 error):",
        "  " + ", ".join(f"{k} {v:.3f}" for k, v in composite.items()),
        "",
        f"planning in the real env (reward model R^2 on held-out transitions: {r2:.2f}); returns over "
        f"{cfg.eval_episodes} episodes of {cfg.episode_length} steps, same env seeds:",
    ]
    for name, value in returns.items():
        lines.append(f"  {name:<16} {float(value.mean()):7.1f} +- {float(value.std()):5.1f}")
    wins = int((returns["planner"] > returns["random skills"]).sum())
    lines.append(f"  planner beats random skills in {wins} of {cfg.eval_episodes} paired episodes")
    lines += ["", f"learning curve of the recorded run {cfg.curve} (episodes of {cfg.curve_episode_length} steps; "
              f"random actions {random_level:.1f}):"]  # fmt: skip
    lines.append(
        "  " + ", ".join(f"{int(r['step'])}: {r['reward']:.1f}" for r in curve) if curve else "  (not found)"
    )
    return lines


if __name__ == "__main__":
    main()
