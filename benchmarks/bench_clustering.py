"""Benchmark of :func:`torchrl_sileo.skills.kmedoids` against ``kmedoids.fasterpam`` (GPL-3, reference only).

Data: 50k synthetic 38-dimensional actions (dog-sized), drawn around 32 random centres in ``[-1, 1]^38``
with Gaussian noise (std 0.3) and clipped, as a pre-trained policy's actions cluster. ``k = 16``.

Figures (each a ratio against FasterPAM measured in the same run):

* 20k subset, full distance matrix: time and loss of ours vs ``kmedoids.fasterpam`` (same float32 matrix,
  ``n_cpu`` = ``--threads``).
* 20k subset, our default sampled mode: time and loss vs FasterPAM.
* 50k, our sampled mode: time, peak resident memory (``resource`` in a fresh subprocess, so the 20k matrices
  do not count), and the loss of its medoids on the 20k subset relative to FasterPAM's loss there.

Run: ``PYTHONPATH=$PWD python benchmarks/bench_clustering.py [--threads 2]``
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

from torchrl_sileo.skills.clustering import kmedoids

logger = logging.getLogger("bench_clustering")
K = 16


def _data(n: int = 50_000, d: int = 38, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(32, d, generator=g) * 2 - 1
    idx = torch.randint(32, (n,), generator=g)
    return (centres[idx] + 0.3 * torch.randn(n, d, generator=g)).clamp(-1, 1)


def _loss_on(x: torch.Tensor, medoids: torch.Tensor) -> float:
    return float(torch.cdist(x, medoids).min(1).values.double().sum())


def _sampled_50k(seed: int) -> dict:
    x = _data()
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    res = kmedoids(x, K, generator=torch.Generator().manual_seed(seed))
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
    parser.add_argument("--part", default="all", choices=["all", "sampled50k"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.part == "sampled50k":
        sys.stdout.write(json.dumps(_sampled_50k(args.seed)))
        return
    import kmedoids as kmedoids_ref  # GPL-3: benchmark reference only

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = subprocess.run(
        [
            sys.executable,
            __file__,
            "--part",
            "sampled50k",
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
    x = _data()
    sub = x[:20_000]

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
    full = kmedoids(sub, K, max_full=20_000, generator=torch.Generator().manual_seed(args.seed))
    t_full = time.perf_counter() - t
    t = time.perf_counter()
    samp = kmedoids(sub, K, generator=torch.Generator().manual_seed(args.seed))
    t_samp = time.perf_counter() - t
    loss50_on_sub = _loss_on(sub, x[torch.tensor(s50["medoid_indices"])])

    logger.info("threads=%d seed=%d k=%d", args.threads, args.seed, K)
    logger.info("20k full  : fasterpam %.2f s (+ %.2f s matrix), loss %.1f", t_ref, t_matrix, ref_loss)
    logger.info(
        "20k full  : ours %.2f s (matrix included), loss ratio %.4f, time ratio %.2f (vs fasterpam + matrix)",
        t_full,
        float(full.loss) / ref_loss,
        t_full / (t_ref + t_matrix),
    )
    logger.info(
        "20k sample: ours %.2f s, loss ratio %.4f, time ratio %.2f",
        t_samp,
        float(samp.loss) / ref_loss,
        t_samp / (t_ref + t_matrix),
    )
    logger.info(
        "50k sample: ours %.2f s, peak RSS %.0f MiB (+%.0f MiB over the loaded data), "
        "loss of its medoids on the 20k subset / fasterpam's %.4f",
        s50["time_s"],
        s50["peak_rss_mib"],
        s50["peak_rss_increase_mib"],
        loss50_on_sub / ref_loss,
    )


if __name__ == "__main__":
    main()
