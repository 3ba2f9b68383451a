"""Evaluation of policies in G^N. First the exact, model-based ground truth:

Every stationary pair induces a chain that from state ``s`` moves to ``0`` with probability
``q_s`` (arrival) and to ``n(s) = min(s + 1, N - 1)`` otherwise. For a discount ``eta`` in
``(0, 1]`` (``eta = 1``: the average cost ``J~`` of eq. obja) the relative values
``u_s = V_s - V_0`` and the normalised value ``W = (1 - eta) V_0`` (the average cost when
``eta = 1``) solve

    u_s + W = r_s + eta (1 - q_s) u_{n(s)},    u_0 = 0,

an upper-bidiagonal system: with ``U`` its matrix, ``W = (U^-1 r)_0 / (U^-1 1)_0`` (reward per
cycle over cycle length, the renewal-reward form) and ``u = U^-1 r - W U^-1 1``. One banded
solve is ``O(N)``, never forms ``1/(1 - eta)``-sized numbers, and so works at ``eta = 1 - 1e-8``.

Conventions: policies are arrays ``[N, m]`` (controller) and ``[N, n]`` (attacker) of action
probabilities; action 0 is "idle" (no transmission / no attack), so ``p_transmit`` and
``p_attack`` are the stationary probabilities of a non-zero action.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_banded

from .errors import ConfigError
from .game import SchedulingGame

__all__ = [
    "chain_values",
    "stationary_distribution",
    "PairEvaluation",
    "evaluate_pair",
    "best_response",
    "nash_conv",
    "thresholds",
    "objective_eta",
]

# With eta = 1 and q_{N-1} = 0 the last state is absorbing and U is singular; the gain is then
# the limit of the normalised discounted value, which this eta reaches to ~1e-12 relative.
_ABSORBING_ETA = 1.0 - 1e-12


def objective_eta(game: SchedulingGame) -> float:
    """The ``eta`` the stationary objectives use: 1 for the average cost, else ``game.eta``."""
    return 1.0 if game.objective == "average" else game.eta


def chain_values(r: np.ndarray, q: np.ndarray, eta: float = 1.0) -> tuple[float, np.ndarray]:
    """Normalised value ``W`` and relative values ``u`` (``u_0 = 0``) of the chain ``(r, q)``."""
    N = r.shape[0]
    fail = 1.0 - q
    last = 1.0 - eta * fail[-1]
    if last <= 0.0:
        eta = _ABSORBING_ETA
        last = 1.0 - eta * fail[-1]
    ab = np.empty((2, N))
    ab[0, 0] = 0.0
    ab[0, 1:] = -eta * fail[:-1]
    ab[1, :] = 1.0
    ab[1, -1] = last
    sol = solve_banded((0, 1), ab, np.stack([r, np.ones(N)], axis=1), check_finite=False)
    W = sol[0, 0] / sol[0, 1]
    u = sol[:, 0] - W * sol[:, 1]
    u[0] = 0.0
    return float(W), u


def stationary_distribution(q: np.ndarray) -> np.ndarray:
    """Long-run state distribution of the chain started in state 0.

    ``mu_s`` is proportional to the survival ``prod_{t<s} (1 - q_t)``, with the aggregated last
    state holding ``mu_{N-2} (1 - q_{N-2}) / q_{N-1}``; if the last state is absorbing and
    reachable it carries all the mass.
    """
    N = q.shape[0]
    fail = np.clip(1.0 - q, 0.0, 1.0)
    surv = np.ones(N)
    surv[1:] = np.cumprod(fail[:-1])
    if q[-1] > 0:
        surv[-1] = surv[-1] / q[-1]
    elif surv[-1] > 0:
        out = np.zeros(N)
        out[-1] = 1.0
        return out
    return surv / surv.sum()


def _pair_chain(game: SchedulingGame, x: np.ndarray, y: np.ndarray, stage=None):
    stage = game.stage_cost() if stage is None else stage
    r = np.einsum("si,sij,sj->s", x, stage, y)
    q = np.einsum("si,ij,sj->s", x, game.success, y)
    return r, q


@dataclass
class PairEvaluation:
    value: float  # average cost J~ (eta = 1) or (1 - eta)-normalised value from state 0
    relative_values: np.ndarray
    stationary: np.ndarray
    p_transmit: float
    p_attack: float
    arrival: np.ndarray  # q_s
    stage_cost: np.ndarray  # r_s, the expected stage cost from state s


def evaluate_pair(game: SchedulingGame, x: np.ndarray, y: np.ndarray, eta: float | None = None) -> PairEvaluation:
    """Exact value, stationary law, ``p_transmit`` and ``p_attack`` of a stationary pair."""
    x, y = _check_policy(game, x, "controller"), _check_policy(game, y, "attacker")
    eta = objective_eta(game) if eta is None else eta
    r, q = _pair_chain(game, x, y)
    W, u = chain_values(r, q, eta)
    mu = stationary_distribution(q)
    return PairEvaluation(
        value=W,
        relative_values=u,
        stationary=mu,
        p_transmit=float(mu @ (1.0 - x[:, 0])),
        p_attack=float(mu @ (1.0 - y[:, 0])),
        arrival=q,
        stage_cost=r,
    )


def _check_policy(game: SchedulingGame, p, player: str) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    k = game.n_controller if player == "controller" else game.n_attacker
    if p.shape != (game.N, k):
        raise ConfigError(f"the {player} policy must have shape ({game.N}, {k}) for this game, got {p.shape}")
    if np.any(p < -1e-12) or np.any(np.abs(p.sum(-1) - 1.0) > 1e-9):
        raise ConfigError(f"the {player} policy must hold probability vectors (non-negative, summing to 1)")
    return p


def forced_mask(game: SchedulingGame, player: str) -> np.ndarray | None:
    """Boolean ``[N, k]`` of allowed actions, or None when every action is allowed."""
    if game.forced is None:
        return None
    k = game.n_controller if player == "controller" else game.n_attacker
    mask = np.ones((game.N, k), dtype=bool)
    mask[-1] = False
    mask[-1, game.forced[0] if player == "controller" else game.forced[1]] = True
    return mask


def mdp_policy_iteration(
    cost: np.ndarray,
    success: np.ndarray,
    *,
    eta: float,
    maximise: bool,
    mask: np.ndarray | None = None,
    init: np.ndarray | None = None,
    max_iter: int = 10_000,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Howard's policy iteration for a one-player problem on the holding-time chain.

    ``cost[s, k]`` and ``success[s, k]`` are the expected stage cost and arrival probability of
    action ``k`` in state ``s``. Returns ``(W, u, actions)``. Each evaluation is one banded solve.
    """
    N, K = cost.shape
    sign = -1.0 if maximise else 1.0
    obj = sign * cost
    if mask is not None:
        obj = np.where(mask, obj, np.inf)
    nxt = np.minimum(np.arange(N) + 1, N - 1)
    a = np.argmin(obj, axis=1) if init is None else np.asarray(init).copy()
    if mask is not None:
        bad = ~mask[np.arange(N), a]
        a[bad] = np.argmin(obj[bad], axis=1)
    rows = np.arange(N)
    for _ in range(max_iter):
        W, u = chain_values(cost[rows, a], success[rows, a], eta)
        Qa = obj + sign * eta * (1.0 - success) * u[nxt][:, None]
        if mask is not None:
            Qa = np.where(mask, Qa, np.inf)
        best = np.argmin(Qa, axis=1)
        cur = Qa[rows, a]
        improve = Qa[rows, best] < cur - 1e-12 * (np.abs(cur) + 1.0)
        if not improve.any():
            return W, u, a
        a = np.where(improve, best, a)
    raise RuntimeError("policy iteration did not converge")  # pragma: no cover


def best_response(
    game: SchedulingGame, policy: np.ndarray, player: str, eta: float | None = None
) -> tuple[float, np.ndarray]:
    """Best response of ``player`` (``'controller'`` or ``'attacker'``) to the other player's
    stationary ``policy``: ``(value, deterministic policy as one-hot [N, k])``."""
    eta = objective_eta(game) if eta is None else eta
    stage, p = game.stage_cost(), game.success
    if player == "controller":
        y = _check_policy(game, policy, "attacker")
        cost = np.einsum("sij,sj->si", stage, y)
        succ = y @ p.T
        W, _, a = mdp_policy_iteration(cost, succ, eta=eta, maximise=False, mask=forced_mask(game, "controller"))
        k = game.n_controller
    elif player == "attacker":
        x = _check_policy(game, policy, "controller")
        cost = np.einsum("si,sij->sj", x, stage)
        succ = x @ p
        W, _, a = mdp_policy_iteration(cost, succ, eta=eta, maximise=True, mask=forced_mask(game, "attacker"))
        k = game.n_attacker
    else:
        raise ConfigError(f"player must be 'controller' or 'attacker', got {player!r}")
    return W, np.eye(k)[a]


def nash_conv(game: SchedulingGame, x: np.ndarray, y: np.ndarray, eta: float | None = None) -> dict:
    """Theorem 2's epsilon, measured: ``max_a J(x, a) - min_c J(c, y)`` (>= 0, 0 at equilibrium).

    Also returns each side's gain from deviating (``attacker_gain = max_a J(x, a) - J(x, y)``,
    ``controller_gain = J(x, y) - min_c J(c, y)``).
    """
    value = evaluate_pair(game, x, y, eta).value
    br_a, _ = best_response(game, x, "attacker", eta)
    br_c, _ = best_response(game, y, "controller", eta)
    return {
        "nash_conv": br_a - br_c,
        "value": value,
        "attacker_best_response": br_a,
        "controller_best_response": br_c,
        "attacker_gain": br_a - value,
        "controller_gain": value - br_c,
    }


def thresholds(policy: np.ndarray) -> int | None:
    """Smallest state with ``P(action != 0) >= 0.5`` (eq. thres), or None if there is none.

    Exact equilibria may mix at one boundary state (NOTES, trap 6): this is a summary only.
    """
    active = 1.0 - np.asarray(policy)[..., 0] >= 0.5
    idx = np.flatnonzero(active)
    return int(idx[0]) if idx.size else None


# --------------------------------------------------------------------------------------------
# Finite horizon (Theorem 1): time-varying policies [K, N, k] evaluated by backward recursion.


def finite_evaluate(game: SchedulingGame, x: np.ndarray, y: np.ndarray, state_cost: np.ndarray) -> float:
    """Per-step expected cost ``V_0(0) / K`` of a time-varying pair over the horizon."""
    K = state_cost.shape[0]
    V = np.zeros(game.N)
    for k in range(K - 1, -1, -1):
        Qk = _finite_q(game, state_cost[k], V)
        V = np.einsum("si,sij,sj->s", x[k], Qk, y[k])
    return float(V[0] / K)


def _finite_q(game: SchedulingGame, c: np.ndarray, V_next: np.ndarray) -> np.ndarray:
    """``Q_k[s, i, j]`` = stage cost plus continuation under the step-k state costs ``c``."""
    nxt = game.next_state
    p = game.success[None]
    return game.action_cost[None] + p * (c[0] + V_next[0]) + (1.0 - p) * (c[nxt] + V_next[nxt])[:, None, None]


def finite_best_response(game: SchedulingGame, policy: np.ndarray, player: str, state_cost: np.ndarray) -> float:
    K = state_cost.shape[0]
    V = np.zeros(game.N)
    mask = forced_mask(game, player)
    for k in range(K - 1, -1, -1):
        Qk = _finite_q(game, state_cost[k], V)
        if player == "controller":
            vals = np.einsum("sij,sj->si", Qk, policy[k])
            V = np.where(mask, vals, np.inf).min(1) if mask is not None else vals.min(1)
        else:
            vals = np.einsum("si,sij->sj", policy[k], Qk)
            V = np.where(mask, vals, -np.inf).max(1) if mask is not None else vals.max(1)
    return float(V[0] / K)


def finite_rates(game: SchedulingGame, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Expected fraction of steps with a transmission / an attack over the horizon from state 0."""
    K, N = x.shape[0], game.N
    dist = np.zeros(N)
    dist[0] = 1.0
    nxt = game.next_state
    p_t = p_a = 0.0
    for k in range(K):
        p_t += dist @ (1.0 - x[k, :, 0])
        p_a += dist @ (1.0 - y[k, :, 0])
        q = np.einsum("si,ij,sj->s", x[k], game.success, y[k])
        new = np.zeros(N)
        new[0] = dist @ q
        np.add.at(new, nxt, dist * (1.0 - q))
        dist = new
    return float(p_t / K), float(p_a / K)


def rare_state_share(game: SchedulingGame, x: np.ndarray, y: np.ndarray, T: int, visits: float = 30.0,
                     ev: PairEvaluation | None = None) -> float:
    """Share of ``|J~|`` contributed by states expected to be visited fewer than ``visits``
    times in ``T`` steps. Costs grow like ``rho(A)^(2 tau)``: when this share is large a
    simulation of length ``T`` cannot see the states its average depends on, and its batch-means
    standard error understates the error (the estimate is biased low in practice). ``ev``: the
    pair's average-cost evaluation, if already computed."""
    ev = evaluate_pair(game, x, y, eta=1.0) if ev is None else ev
    contrib = np.abs(ev.stationary * ev.stage_cost)
    rare = ev.stationary * T < visits
    return float(contrib[rare].sum() / max(contrib.sum(), 1e-300))


def untruncated_value(game: SchedulingGame, x: np.ndarray, y: np.ndarray, max_extra: int = 20000,
                      ev: PairEvaluation | None = None) -> float:
    """Average cost of the pair in the *untruncated* game, the last state's play extended to all
    ``tau >= N - 1``: what the closed loop (whose holding time is not capped) actually pays.
    ``inf`` when the tail diverges (``(1 - q_{N-1}) rho(A)^2 >= 1``)."""
    from .system import cost_table

    ev = evaluate_pair(game, x, y, eta=1.0) if ev is None else ev
    q = float(ev.arrival[-1])
    if q <= 0.0:
        return float("inf")
    fail = 1.0 - q
    ratio = fail * max(game.system.rho ** 2, 1.0)  # geometric rate of the tail's terms
    if ratio >= 1.0:
        return float("inf")
    L = int(min(max_extra, 1.5 * np.log(1e-17) / np.log(ratio) + 10)) if ratio > 0 else 1
    try:
        c = cost_table(game.system, game.N + L)
    except ConfigError:
        return float("inf")
    xs, ys = x[-1], y[-1]
    acost = float(xs @ game.action_cost @ ys)
    tail = c[game.N: game.N + L + 1]  # state cost after a failure from tau = N-1, N, ...
    weights = q * fail ** np.arange(tail.size)  # P(the tail excursion sits at depth t)
    if weights[-1] * tail[-1] > 1e-12 * abs(weights[:-1] @ tail[:-1]):
        return float("inf")  # not summable within max_extra steps: the tail diverges
    r_tail = acost + q * c[0] + fail * float(weights @ tail)
    r = ev.stage_cost
    # the mass at the aggregated state is spread geometrically over tau >= N-1; the stage cost
    # there is the tail's mean
    return float(ev.stationary[:-1] @ r[:-1] + ev.stationary[-1] * r_tail)


# --------------------------------------------------------------------------------------------
# python -m dosrl.evaluate


def _model_overrides(overrides: list[str]) -> list[str]:
    """Overrides that define the model (system and game), as given on a command line."""
    keep = []
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0]
        if key.split(".", 1)[0] in ("system", "game"):
            keep.append(o)
    return keep


def _policies_for(cfg, game, data: dict | None):
    """(controller, attacker, source) from the loaded ``checkpoint=`` (``data``) or ``policy=``."""
    from .checkpoint import check_signature
    from .policies import random_policy, threshold_policy

    pol = cfg.get("policy")
    if cfg.get("checkpoint") and pol:
        raise ConfigError("give either checkpoint=PATH or policy=threshold|random, not both")
    if data is not None:
        check_signature(data, game, f"checkpoint {cfg.checkpoint}")
        x, y = data["controller"].numpy(), data["attacker"].numpy()
        if x.ndim != 2:
            raise ConfigError(f"checkpoint {cfg.checkpoint} holds a time-varying (finite-horizon) policy; "
                              "Monte Carlo evaluation takes stationary policies")
        return x, y, f"checkpoint {cfg.checkpoint}"
    if not pol:
        raise ConfigError("nothing to evaluate: give checkpoint=PATH or policy=threshold|random")
    N, m, n = game.N, game.n_controller, game.n_attacker
    if pol.name == "threshold":
        own = cfg.eval.get("attacker", "policy") == "policy"
        return (threshold_policy(N, m, pol.controller), threshold_policy(N, n, pol.attacker),
                f"thresholds (controller {pol.controller}" + (f", attacker {pol.attacker})" if own else ")"))
    if pol.name == "random":
        return random_policy(N, m), random_policy(N, n), "uniform random"
    raise ConfigError(f"policy = {pol.name!r} is not one of ['threshold', 'random']")


def evaluate_command(cfg) -> dict:
    from . import app
    from .checkpoint import load_checkpoint

    ev_cfg = cfg.eval
    data = load_checkpoint(cfg.checkpoint) if cfg.get("checkpoint") else None
    if data is not None:
        # The checkpoint's own game, with this command line's system/game overrides on top.
        saved = data.get("overrides") or []
        model_cfg = app.compose(_model_overrides(saved) + _model_overrides(app.task_overrides()))
        system, game = app.build(model_cfg)
    else:
        system, game = app.build(cfg)
    x, y, source = _policies_for(cfg, game, data)
    mode = str(ev_cfg.attacker)
    nash = None
    if mode == "policy":
        nash = nash_conv(game, x, y, eta=1.0)["nash_conv"]
    elif mode == "best_response":
        _, y = best_response(game, x, "attacker", eta=1.0)
        source += ", attacker: exact best response"
    elif mode == "q_learning":
        from .solvers.nash_q import adaptive_attacker_run

        return adaptive_attacker_run(cfg, system, game, x, source)
    else:
        raise ConfigError(f"eval.attacker = {mode!r} is not one of ['policy', 'best_response', 'q_learning']")
    out = mc_report(game, x, y, ev_cfg, source, nash, device=str(cfg.get("device", "cpu")), attacker=mode)
    app.write_outputs(app.run_dir(), out, "eval.json")
    print(format_eval(out), flush=True)
    print(f"  eval: {app.run_dir() / 'eval.json'}", flush=True)
    return out


def mc_report(game, x, y, ev_cfg, source: str, nash, device="cpu", attacker="policy") -> dict:
    """Monte Carlo score of a pair with its exact prediction: the contents of ``eval.json``."""
    from .montecarlo import monte_carlo

    res = monte_carlo(
        game, x, y, env=str(ev_cfg.get("env", "scheduling")), T=ev_cfg.get("T", 1_000_000),
        batch=ev_cfg.get("batch", 10_000), seed=int(ev_cfg.get("seed", 0)), burn_in=ev_cfg.get("burn_in"),
        device=device, method=str(ev_cfg.get("method", "fused")),
    )
    out = res.as_dict()
    out.update({
        "nash_conv": nash,
        "exact_value": evaluate_pair(game, x, y, eta=1.0).value,
        "attacker": attacker,
        "policy": source,
        "T": int(ev_cfg.get("T", 1_000_000)),
        "seed": int(ev_cfg.get("seed", 0)),
        "N": game.N,
        "z_score": (res.avg_cost - res.predicted_cost) / res.stderr if res.stderr > 0 else None,
    })
    return out


def format_eval(r: dict) -> str:
    lines = [
        f"dosrl.evaluate — {r['policy']} on {r['env']} (N = {r['N']})",
        f"  Monte Carlo cost       {r['avg_cost']:.6g} +- {r['stderr']:.3g}  ({r['steps']} steps, {r['batch']} envs, burn-in {r['burn_in']})",
        f"  predicted (exact)      {r['predicted_cost']:.6g}" + ("   [tr(SQ) + J~]" if r["env"] == "closed_loop" else "   [J~]"),
    ]
    if r.get("z_score") is not None:
        lines.append(f"  (MC - exact) / stderr  {r['z_score']:+.2f}")
    if r["env"] == "closed_loop" and r["predicted_cost_untruncated"] != r["predicted_cost"]:
        lines.append(f"  untruncated holding   {r['predicted_cost_untruncated']:.6g}  (the closed loop does not cap tau at N-1)")
    lines += [
        f"  p_transmit, p_attack   {r['p_transmit']:.4f}, {r['p_attack']:.4f}",
        f"  NashConv               {'-' if r['nash_conv'] is None else format(r['nash_conv'], '.3g')}",
        f"  speed                  {r['steps_per_s']:.3g} env-steps/s ({r['seconds']:.2f} s)",
    ]
    if not r["reliable"]:
        lines.append(f"  warning: {100 * r['rare_state_share']:.1f}% of the value sits in rarely visited states; raise eval.T")
    return "\n".join(lines)


def _hydra_entry():
    import hydra

    from . import app

    @hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
    def _main(cfg):
        return app.guarded(evaluate_command)(cfg)

    _main()


if __name__ == "__main__":
    _hydra_entry()
