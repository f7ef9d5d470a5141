"""Reference values shared by several test modules, each with where it comes from."""

#: The shortest feasible horizon of Problem 1 at t = 0 [s] per Table 1 state (paper configuration,
#: horizons on the delta = 0.1 s grid), controllers A and B: measured by the search of
#: rti_qih.horizon (tests/test_horizon.py, slow) and checked in CI by bisection with an
#: independent certificate (feasible: a plan verified on its own RK4 rollout; one step shorter:
#: the least reachable terminal level exceeds alpha).  The paper's horizons, 1 s and 2 s, are the
#: largest values, A exactly and B 0.2 s above.
TABLE1_MIN_HORIZON_S = {"A": (0.9, 0.9, 1.0, 1.0), "B": (1.6, 1.6, 1.8, 1.8)}

#: The documented keys of the time-budgeted loop's JSON report (docs/user-guide.md, *The real-time loop*): the
#: report and each initial state's entry.
LOOP_KEYS = {"controller", "config", "terminal", "facets", "budget_s", "mode", "period_s", "delta", "N",
             "duration_s", "samples", "deadline_misses", "fallbacks", "late_solutions_replaced", "latency_us",
             "cost_total", "states", "note"}
LOOP_STATE_KEYS = {"x0_physical", "x0", "samples", "deadline_misses", "fallbacks", "late_solutions_replaced",
                   "status_counts", "latency_us", "osqp_time_limit_us", "osqp_iterations", "cost", "input_margin",
                   "state_margin", "max_input_violation", "max_state_violation", "inputs_finite", "terminal_time",
                   "startup_s"}
