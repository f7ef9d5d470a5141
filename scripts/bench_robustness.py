"""Robustness study of the RTI controller: model mismatch, input disturbance, measurement noise.

Closed loops (rti_qih.closed_loop.simulate: the plant is its own Model, RK4 200 substeps per
sample, constraints checked on the fine grid) from the four Table 1 states, for:

  nominal             plant = controller model
  m+10%,J+10% ...     plant with m and J each scaled by 0.9 or 1.1 (four corners)
  input_noise         u_plant = u + w, w uniform in +-INPUT_NOISE (per sample, fixed seed)
  measurement_noise   x_measured = x + v, v uniform in +-MEAS_NOISE (per sample, fixed seed)
  combined            the worst mismatch corner + both noises

Reported per scenario (worst over the four states): the largest state-bound violation on the
plant [rad] (|x1| - 135 deg, on the fine grid), the largest input violation of the controller's
output (U) and of the disturbed plant input, the neighbourhood of the origin reached (largest
|x| and largest E(x) over the last `--tail` seconds), |x(T)|, whether Omega was entered, and the
per-step status counts.  If a scenario violates the state bound by more than `--margin`, it is
re-run with the path bounds tightened by t in TIGHTENINGS_DEG
(robot_problem(..., h_min=-135 deg + t, h_max=135 deg - t)); the violation is always measured
against the physical bound 135 deg, reported under "tightened".

Two groups of initial states: the four Table 1 states (the paper's horizon) and two
"bound-riding" states (245 deg, 1.3 rad/s) and (255 deg, 1.2 rad/s) at T_p = 2 s, whose optimal
plans ride phi = 270 deg.

Prints one JSON object.  Usage: python scripts/bench_robustness.py [--controller A] [--config realtime]
[--duration 10] [--tail 2] [--margin 1e-3]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rti_qih.closed_loop import simulate  # noqa: E402
from rti_qih.models import robot_arm_cart  # noqa: E402
from rti_qih.robot_example import robot_problem  # noqa: E402
from rti_qih.rti import RTIController  # noqa: E402

#: Bounded additive input noise [Nm, N]: 5 % of the input bounds (20 Nm, 10 N).
INPUT_NOISE = np.array([1.0, 0.5])
#: Bounded state-measurement noise [rad, rad/s, m, m/s]: 0.2 deg, 0.01 rad/s, 1 mm, 0.01 m/s.
MEAS_NOISE = np.array([math.radians(0.2), 0.01, 0.001, 0.01])
J_NOMINAL = robot_arm_cart.model().params["J"]
CORNERS = {"m+10%,J+10%": (1.1, 1.1), "m-10%,J-10%": (0.9, 0.9), "m+10%,J-10%": (1.1, 0.9), "m-10%,J+10%": (0.9, 1.1)}


def uniform_hook(bound: np.ndarray, seed: int):
    """hook(k, v) -> v + w_k, w_k uniform in [-bound, bound], reproducible per sample index k."""
    def hook(k, v):
        w = np.random.default_rng([seed, k]).uniform(-bound, bound)
        return v + w
    return hook


def scenarios() -> dict:
    """name -> (plant scale (m, J) or None, input noise, measurement noise)."""
    out = {"nominal": (None, False, False)}
    out.update({name: (scale, False, False) for name, scale in CORNERS.items()})
    out["input_noise"] = (None, True, False)
    out["measurement_noise"] = (None, False, True)
    out["combined"] = ((1.1, 0.9), True, True)  # filled in with the worst corner at run time
    return out


def run_case(ocp, x0, duration, scale, input_noise, meas_noise, tail, seed):
    """One closed loop; returns its figures (dict)."""
    plant = None if scale is None else robot_arm_cart.model(m=scale[0], J=scale[1] * J_NOMINAL)
    ctrl = RTIController(ocp, terminal=None, record_capacity=max(20000, int(duration / ocp.delta) + 2))
    res = simulate(ctrl, ocp, x0, duration, plant=plant,
                   input_disturbance=uniform_hook(INPUT_NOISE, seed) if input_noise else None,
                   measurement_noise=uniform_hook(MEAS_NOISE, seed + 1) if meas_noise else None)
    k_tail = int(round((duration - tail) / ocp.delta))
    norms = np.linalg.norm(res.x[k_tail:], axis=1)
    levels = ocp.terminal.level(ocp.model, res.x[k_tail:])
    u_plant = res.u + (np.array([np.random.default_rng([seed, k]).uniform(-INPUT_NOISE, INPUT_NOISE)
                                 for k in range(res.u.shape[0])]) if input_noise else 0.0)
    plant_input_violation = float(np.max(np.maximum(u_plant - ocp.u_max, ocp.u_min - u_plant), initial=0.0))
    # the violation of the physical bound |x1| <= 135 deg (a tightened OCP reports against its own)
    hvals = ocp.model.path(res.x_fine)
    x_viol = float(np.max(np.maximum(hvals - ocp.model.h_max, ocp.model.h_min - hvals), initial=0.0))
    return {"state_violation_rad": max(x_viol, 0.0),
            "controller_input_violation": res.max_input_violation,
            "plant_input_violation": max(plant_input_violation, 0.0),
            "tail_max_norm": float(norms.max()), "tail_max_level": float(levels.max()),
            "final_norm": float(np.linalg.norm(res.x[-1])), "terminal_reached": res.terminal_reached,
            "finite": bool(np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))),
            "status_counts": dict(Counter(ctrl.records.status_names()))}


def summarise(cases: list[dict]) -> dict:
    """Worst case over the states of one scenario."""
    counts: Counter = Counter()
    for c in cases:
        counts.update(c["status_counts"])
    return {"state_violation_rad": max(c["state_violation_rad"] for c in cases),
            "state_violation_deg": math.degrees(max(c["state_violation_rad"] for c in cases)),
            "controller_input_violation": max(c["controller_input_violation"] for c in cases),
            "plant_input_violation": max(c["plant_input_violation"] for c in cases),
            "tail_max_norm": max(c["tail_max_norm"] for c in cases),
            "tail_max_level": max(c["tail_max_level"] for c in cases),
            "final_norm": max(c["final_norm"] for c in cases),
            "terminal_reached": all(c["terminal_reached"] for c in cases),
            "finite": all(c["finite"] for c in cases),
            "status_counts": dict(counts),
            "per_state": cases}


def run_scenario(ocp, states, duration, spec, tail, seed) -> dict:
    scale, inoise, mnoise = spec
    return summarise([run_case(ocp, x0, duration, scale, inoise, mnoise, tail, seed + 10 * i)
                      for i, x0 in enumerate(states)])


#: Groups of initial states (Table 1 coordinates) and the horizon they are run with [s] (None: the
#: paper's).  "bound_riding": the arm moves fast towards phi = 270 deg and the optimal plan rides the
#: bound, so a plant with more inertia than the model overshoots it.
GROUPS = {"table1": (robot_arm_cart.TABLE1_STATES, None),
          "bound_riding": (((245.0, 1.3, 0.635, 0.0), (255.0, 1.2, 0.635, 0.0)), 2.0)}
#: Tightenings of the path bound tried when a scenario violates it by more than the margin [deg].
TIGHTENINGS_DEG = (0.5, 1.0, 2.0, 3.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=("A", "B"), default="A")
    ap.add_argument("--config", choices=("paper", "realtime"), default="realtime")
    ap.add_argument("--duration", type=float, default=10.0, help="closed-loop length [s] (default 10)")
    ap.add_argument("--tail", type=float, default=2.0, help="window at the end for the neighbourhood [s] (default 2)")
    ap.add_argument("--margin", type=float, default=1e-3,
                    help="allowed state-bound violation on the plant [rad] before tightening (default 1e-3)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = {"controller": args.controller, "config": args.config, "duration_s": args.duration, "tail_s": args.tail,
           "margin_rad": args.margin, "input_noise_bound": INPUT_NOISE.tolist(),
           "measurement_noise_bound": MEAS_NOISE.tolist(), "groups": {}}
    for group, (phys, horizon) in GROUPS.items():
        ocp = robot_problem(args.controller, args.config, horizon=horizon)
        states = robot_arm_cart.to_deviation(np.array(phys, dtype=float))
        g = out["groups"][group] = {"states_physical": [list(p) for p in phys], "horizon_s": ocp.horizon,
                                    "scenarios": {}, "tightened": {}}
        results = g["scenarios"]
        specs = scenarios()
        for name, spec in specs.items():
            if name == "combined":  # the mismatch corner with the largest violation, then neighbourhood
                worst = max(CORNERS, key=lambda c: (results[c]["state_violation_rad"], results[c]["tail_max_norm"]))
                specs[name] = spec = (CORNERS[worst], True, True)
                g["combined_corner"] = worst
            results[name] = run_scenario(ocp, states, args.duration, spec, args.tail, args.seed)
        for name, r in results.items():
            if r["state_violation_rad"] <= args.margin:
                continue
            sweep = g["tightened"][name] = {}
            for tdeg in TIGHTENINGS_DEG:
                x1max = robot_arm_cart.X1_MAX - math.radians(tdeg)
                tight = robot_problem(args.controller, args.config, horizon=horizon, h_min=[-x1max], h_max=[x1max])
                tr = run_scenario(tight, states, args.duration, specs[name], args.tail, args.seed)
                sweep[f"{tdeg:g}deg"] = tr
    out["wall_time_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
