"""How often the train recipe's replay buffer samples the running episode: stored every step vs whole episodes.

The buffer is the recipe's (:func:`~torchrl_sileo.agents.replay.make_replay_buffer`: torchrl's ``SliceSampler``
over the ``"episode"`` ids, slices of ``horizon`` transitions), filled by a
:class:`~torchrl_sileo.agents.replay.ReplayStore` one collected step at a time as the trainer does, over ``K``
whole episodes of ``L`` steps and then ``n`` steps of the next (the running one). At each ``n`` it samples
``draws`` batches and reports the share of the sampled transitions that belong to the running episode, the same
share under a baseline measured on the same buffer (transitions drawn uniformly from the stored ones) and their
ratio: how many times more often than uniform the running episode's transitions are sampled. The newest whole
episode's ratio is reported beside it.

``SliceSampler`` draws a stored episode uniformly, then a start uniformly in it (episodes shorter than the
horizon are left out). The official TD-MPC2 buffer (``tdmpc2/common/buffer.py``) is the same sampler
(``SliceSampler(traj_key="episode", strict_length=True, num_slices=batch_size)``, slices of horizon + 1
observations) over a ``LazyTensorStorage`` to which ``trainer/online_trainer.py`` adds each episode when it
ends (``buffer.add(torch.cat(self._tds))``): every stored episode is complete and, DMControl's episodes having
one length, the slices are uniform over the stored transitions (up to the horizon - 1 steps at each episode's
end that start no slice). ``buffer_store=episode`` stores the same way; ``buffer_store=step`` extends the buffer
at every step, which makes the running episode, however short, one of the ``K + 1`` episodes drawn from.

Run: ``PYTHONPATH=$PWD python benchmarks/bench_replay_sampling.py [--episodes 5 20] [--length 500]`` (seconds);
``--quick``: 2 episodes of 50 steps, a smoke run of the same code (the tests run it).
"""

from __future__ import annotations

import argparse
import time

import torch
from _quick import parse_args
from tensordict import TensorDict

from torchrl_sileo.agents.replay import ReplayStore, make_replay_buffer


def _collected(t: int, length: int) -> TensorDict:
    """Step ``t`` of one env as a torchrl Collector gives it: a trajectory id and the episode's end."""
    return TensorDict({
        "observation": torch.full((1, 4), float(t)),
        "collector": {"traj_ids": torch.tensor([t // length])},
        "next": {"done": torch.tensor([[t % length == length - 1]])},
    }, [1])  # fmt: skip


def _shares(buffer, running: int, newest: int, draws: int) -> dict[str, float]:
    """Shares of the sampled and of uniformly drawn stored transitions from the ``running`` and ``newest``
    episodes."""
    sampled = torch.cat([buffer.sample()["episode"].flatten() for _ in range(draws)])
    stored = buffer[:]["episode"].flatten()
    uniform = stored[torch.randint(stored.numel(), (100 * sampled.numel(),))]  # cheap: 100 times as many
    return {f"{kind}_{name}": float((ids == episode).float().mean())
            for kind, ids in (("sampled", sampled), ("uniform", uniform))
            for name, episode in (("running", running), ("newest", newest))}  # fmt: skip


def _ratio(sampled: float, uniform: float) -> str:
    return f"{sampled / uniform:7.2f}x" if uniform > 0 else "     --"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[5, 20], help="whole episodes stored (K)")
    parser.add_argument(
        "--length", type=int, default=500, help="steps per episode (L; DMControl at repeat 2)"
    )
    parser.add_argument("--running", type=int, nargs="+", default=[3, 10, 50, 250, 499],
                        help="steps of the running episode (n)")  # fmt: skip
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=256, help="slices per batch")
    parser.add_argument("--draws", type=int, default=20, help="batches sampled at each point")
    parser.add_argument("--seed", type=int, default=0)
    quick = {"episodes": [2], "length": 50, "running": [3, 10, 49], "batch_size": 32, "draws": 4}
    args = parse_args(parser, quick)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    print(f"L = {args.length}-step episodes, horizon {args.horizon}, {args.draws} x {args.batch_size} slices per "
          "point; ratio = share of the sampled transitions / share of uniformly drawn stored transitions")  # fmt: skip
    print(f"{'mode':>8} {'K':>3} {'n':>4} {'stored':>7} {'running: sampled':>17} {'uniform':>8} {'ratio':>8} "
          f"{'newest whole: ratio':>20}")  # fmt: skip
    summary = {}
    for k in args.episodes:
        for mode in ("step", "episode"):
            capacity = k * args.length + max(args.running) + 1
            buffer = make_replay_buffer(
                capacity, num_envs=1, horizon=args.horizon, batch_size=args.batch_size
            )
            store = ReplayStore(buffer, mode)
            probes = sorted(set(args.running))
            for t in range(k * args.length + probes[-1]):
                store.add(_collected(t, args.length))
                n = t + 1 - k * args.length
                if n in probes:
                    s = _shares(buffer, running=k, newest=k - 1, draws=args.draws)
                    ratio = _ratio(s["sampled_running"], s["uniform_running"])
                    summary[mode, k, n] = ratio
                    print(f"{mode:>8} {k:>3} {n:>4} {len(buffer):>7} {s['sampled_running']:>17.4f} "
                          f"{s['uniform_running']:>8.4f} {ratio:>8} "
                          f"{_ratio(s['sampled_newest'], s['uniform_newest']):>20}")  # fmt: skip
    k, n = args.episodes[0], min(args.running)
    print(f"\nafter {k} episodes, {n} steps into the next: its transitions are sampled {summary['step', k, n].strip()} "
          "as often as uniform when stored every step; never when episodes are stored whole (--: not stored)")  # fmt: skip
    print(f"{time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
