"""Benchmark of :func:`torchrl_sileo.skills.kmedoids` against ``kmedoids.fasterpam`` (GPL-3, reference only).

Data: 50k synthetic 38-dimensional actions (dog-sized), drawn around 32 random centres in ``[-1, 1]^38``
with Gaussian noise (std 0.3) and clipped, as a pre-trained policy's actions cluster. ``k = 16``.

Figures (each a ratio against FasterPAM measured in the same run):

* 20k subset, full distance matrix: time and loss of ours vs ``kmedoids.fasterpam`` (same float32 matrix,
  ``n_cpu`` = ``--threads``).
* 20k subset, our default sampled mode: time and loss vs FasterPAM.
* 50k, our sampled mode: time, peak resident memory (``resource`` in a fresh subprocess, so the 20k matrices
  do not count), and the loss of its medoids on the 20k subset relative to FasterPAM's loss there.

Run: ``PYTHONPATH=$PWD python benchmarks/bench_clustering.py [--threads 2]``; ``--quick``: 1000 points, a
500 subset and samples of 100 (``--max-full 200``), the same steps in seconds (the tests run it).
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import subprocess
import sys
import time

import torch
from _quick import parse_args

from torchrl_sileo.skills.clustering import kmedoids

logger = logging.getLogger("bench_clustering")
K = 16


def _data(n: int, d: int = 38, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(32, d, generator=g) * 2 - 1
    idx = torch.randint(32, (n,), generator=g)
    return (centres[idx] + 0.3 * torch.randn(n, d, generator=g)).clamp(-1, 1)


def _loss_on(x: torch.Tensor, medoids: torch.Tensor) -> float:
    return float(torch.cdist(x, medoids).min(1).values.double().sum())


def _sampled_all(seed: int, points: int, max_full: int) -> dict:
    x = _data(points)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    res = kmedoids(x, K, max_full=max_full, generator=torch.Generator().manual_seed(seed))
    elapsed = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "time_s": elapsed,
        "peak_rss_mib": peak / 1024,
        "peak_rss_increase_mib": (peak - base) / 1024,
        "medoid_indices": res.medoid_indices.tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--part", default="all", choices=["all", "sampled"])
    parser.add_argument("--points", type=int, default=50_000, help="actions of the sampled run")
    parser.add_argument("--subset", type=int, default=20_000, help="the first ones, compared with FasterPAM")
    parser.add_argument("--max-full", type=int, default=8192, help="kmedoids' max_full in the sampled runs")
    args = parse_args(parser, {"points": 1000, "subset": 500, "max_full": 200, "threads": 1})
    torch.set_num_threads(args.threads)
    if args.part == "sampled":
        sys.stdout.write(json.dumps(_sampled_all(args.seed, args.points, args.max_full)))
        return
    import kmedoids as kmedoids_ref  # GPL-3: benchmark reference only

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = subprocess.run(
        [
            sys.executable,
            __file__,
            "--part",
            "sampled",
            "--points",
            str(args.points),
            "--max-full",
            str(args.max_full),
            "--threads",
            str(args.threads),
            "--seed",
            str(args.seed),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    s50 = json.loads(out.stdout)
    x = _data(args.points)
    sub = x[: args.subset]
    small, large = (f"{n // 1000}k" if n % 1000 == 0 else str(n) for n in (args.subset, args.points))

    t = time.perf_counter()
    diss = torch.cdist(sub, sub)
    diss.diagonal().zero_()
    t_matrix = time.perf_counter() - t
    t = time.perf_counter()
    ref = kmedoids_ref.fasterpam(diss.numpy(), K, random_state=args.seed, n_cpu=args.threads)
    t_ref = time.perf_counter() - t
    ref_loss = _loss_on(sub, sub[torch.as_tensor(ref.medoids.astype("int64"))])
    del diss

    t = time.perf_counter()
    full = kmedoids(sub, K, max_full=args.subset, generator=torch.Generator().manual_seed(args.seed))
    t_full = time.perf_counter() - t
    t = time.perf_counter()
    samp = kmedoids(sub, K, max_full=args.max_full, generator=torch.Generator().manual_seed(args.seed))
    t_samp = time.perf_counter() - t
    loss50_on_sub = _loss_on(sub, x[torch.tensor(s50["medoid_indices"])])

    logger.info("threads=%d seed=%d k=%d", args.threads, args.seed, K)
    logger.info("%s full  : fasterpam %.2f s (+ %.2f s matrix), loss %.1f", small, t_ref, t_matrix, ref_loss)
    logger.info(
        "%s full  : ours %.2f s (matrix included), loss ratio %.4f, time ratio %.2f (vs fasterpam + matrix)",
        small,
        t_full,
        float(full.loss) / ref_loss,
        t_full / (t_ref + t_matrix),
    )
    logger.info(
        "%s sample: ours %.2f s, loss ratio %.4f, time ratio %.2f",
        small,
        t_samp,
        float(samp.loss) / ref_loss,
        t_samp / (t_ref + t_matrix),
    )
    logger.info(
        "%s sample: ours %.2f s, peak RSS %.0f MiB (+%.0f MiB over the loaded data), "
        "loss of its medoids on the %s subset / fasterpam's %.4f",
        large,
        s50["time_s"],
        s50["peak_rss_mib"],
        s50["peak_rss_increase_mib"],
        small,
        loss50_on_sub / ref_loss,
    )


if __name__ == "__main__":
    main()
