"""A seeded family of heterogeneous network games (``game=network``), for ``bench_network.py``'s K
curve: :func:`random_network` draws, per link, a plant, the success rates and the prices.

Per link ``k`` (one ``numpy.random.default_rng(seed)`` stream, links drawn in order, so the first
``K`` links of a draw do not depend on ``K``):

* ``lam`` uniform in ``[0.8, 0.98]``, ``lam_a`` uniform in ``[0.2, 0.6)`` (below ``lam``);
* the plant, scalar ``A = [[a]]`` or the paper's two-state form ``A = [[a, 1], [0, 1]]``,
  ``B = [[1], [2]]``, ``C = [[1, 1]]`` (a fair coin), with ``a`` uniform in ``[0.9, 0.95 / sqrt(1 -
  lam_a)]``: its spectral radius ``max(a, 1)`` then keeps condition (20), ``lam_a > 1 - 1 /
  rho(A)^2``, with a margin (docs/networks.md);
* ``c_s`` and ``c_a`` log-uniform in ``costs``, ``[500, 8000]`` unless given (the default is 2000;
  ``costs = (1, 10)`` makes the channel's cap bind: tests/test_robustness.py).

``Q``, ``R``, ``W``, ``U`` are identities of the plant's sizes. Run, it lists a draw:

    python benchmarks/network_family.py --K 4 --seed 0
"""

from __future__ import annotations

import argparse
import math

import numpy as np

__all__ = ["random_network", "random_links"]


def random_links(K: int, seed: int, costs: tuple[float, float] = (500.0, 8000.0)) -> list[dict]:
    """The ``K`` links of draw ``seed``: per link ``{"plant": system keys, "lam", "lam_a", "c_s", "c_a"}``
    (the prices log-uniform in ``costs``; the same random stream whatever ``costs`` is)."""
    rng = np.random.default_rng(seed)
    links = []
    for _ in range(K):
        lam = float(rng.uniform(0.8, 0.98))
        lam_a = float(rng.uniform(0.2, 0.6))
        a = float(rng.uniform(0.9, 0.95 / math.sqrt(1.0 - lam_a)))
        if rng.random() < 0.5:
            plant = {"A": [[a]], "B": [[1.0]], "C": [[1.0]], "Q": [[1.0]], "R": [[1.0]], "W": [[1.0]], "U": [[1.0]]}
        else:
            plant = {"A": [[a, 1.0], [0.0, 1.0]], "B": [[1.0], [2.0]], "C": [[1.0, 1.0]],
                     "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "W": [[1.0, 0.0], [0.0, 1.0]], "U": [[1.0]]}
        c_s, c_a = (float(math.exp(rng.uniform(math.log(costs[0]), math.log(costs[1])))) for _ in range(2))
        links.append({"plant": plant, "lam": lam, "lam_a": lam_a, "c_s": c_s, "c_a": c_a})
    return links


def _flow(value) -> str:
    """A value in Hydra's override grammar (nested lists of numbers, dicts of them)."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_flow(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_flow(v) for v in value) + "]"
    return repr(float(value))


def random_network(K: int, seed: int, costs: tuple[float, float] = (500.0, 8000.0)) -> list[str]:
    """The command-line overrides (``python -m dosrl`` or ``dosrl.config.build_model``) of draw
    ``seed`` with ``K`` links: ``game=network`` and its ``plants``, ``lam``, ``lam_a``, ``c_s``,
    ``c_a`` (add ``game.N``, ``game.max_tx``, ``game.max_jam`` as wanted)."""
    links = random_links(K, seed, costs)
    out = ["game=network", "game.plants=" + _flow([link["plant"] for link in links])]
    for key in ("lam", "lam_a", "c_s", "c_a"):
        out.append(f"game.{key}=" + _flow([link[key] for link in links]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--K", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--costs", type=float, nargs=2, default=(500.0, 8000.0), help="c_s and c_a's log-uniform range")
    args = ap.parse_args()
    for k, link in enumerate(random_links(args.K, args.seed, tuple(args.costs))):
        a, kind = link["plant"]["A"][0][0], "scalar" if len(link["plant"]["A"]) == 1 else "2-state"
        print(f"link {k}: {kind} plant, a = {a:.3f}, lam = {link['lam']:.3f}, "
              f"lam_a = {link['lam_a']:.3f}, c_s = {link['c_s']:.0f}, c_a = {link['c_a']:.0f}")
    print(" ".join(f"'{o}'" for o in random_network(args.K, args.seed, tuple(args.costs))))


if __name__ == "__main__":
    main()
