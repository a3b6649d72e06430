"""Smoke run: one random-action episode per family, printing its length and return.

``python -m tcmrl.envs.smoke``
"""

import numpy as np

from tcmrl.envs import FAMILIES, get_family


def main() -> None:
    rng = np.random.default_rng(0)
    for name in FAMILIES:
        fam = get_family(name)
        env = fam.make_env(fam.test_tasks[0])
        env.reset(seed=0)
        ret, steps, end = 0.0, 0, "truncated"
        while True:
            _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, fam.act_dim))
            ret, steps = ret + r, steps + 1
            if term:
                end = "terminated"
            if term or trunc:
                break
        print(f"{name:20s} test task {fam.test_tasks[0]:3d}: {steps:3d} steps ({end}), random return {ret:9.2f}")


if __name__ == "__main__":
    main()
