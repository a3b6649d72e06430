"""Coverage of 95% intervals of a mean at small n: the percentile bootstrap (the report until session 4)
against the Student-t interval (the report since session 5). Normal and skewed (lognormal) data,
n = 2, 3, 6 (seed counts of this project and the paper), Monte Carlo over many samples.

    python benchmarks/interval_coverage.py [--trials 4000] [--resamples 2000]
"""

import argparse

import numpy as np
from scipy.stats import t


def coverage(draw, true_mean: float, n: int, trials: int, resamples: int, rng) -> tuple[float, float]:
    x = draw((trials, n))
    m = x.mean(1)
    half = t.ppf(0.975, n - 1) * x.std(1, ddof=1) / np.sqrt(n)
    t_cov = np.mean(np.abs(m - true_mean) <= half)
    idx = rng.integers(n, size=(trials, resamples, n))  # percentile bootstrap, vectorised over trials
    boot = np.take_along_axis(x[:, None, :].repeat(resamples, 1), idx, 2).mean(2)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=1)
    b_cov = np.mean((lo <= true_mean) & (true_mean <= hi))
    return float(b_cov), float(t_cov)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--trials", type=int, default=4000)
    p.add_argument("--resamples", type=int, default=2000)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    cases = {"normal": (lambda s: rng.normal(0.0, 1.0, s), 0.0),
             "lognormal": (lambda s: rng.lognormal(0.0, 1.0, s), float(np.exp(0.5)))}
    print(f"coverage of nominal 95% intervals ({a.trials} samples each, {a.resamples} bootstrap resamples)")
    print("data       n   percentile bootstrap   Student t")
    for name, (draw, mu) in cases.items():
        for n in (2, 3, 6):
            b, tt = coverage(draw, mu, n, a.trials, a.resamples, rng)
            print(f"{name:9s} {n:2d}   {b:20.3f}   {tt:9.3f}")


if __name__ == "__main__":
    main()
