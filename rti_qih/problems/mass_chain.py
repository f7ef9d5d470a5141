"""A chain of nine masses on a line between two walls, joined by hardening springs, 18 states, 3 inputs.

States: x1..x9 = displacements d_i of the masses from rest [m], x10..x18 = their velocities [m/s].
Inputs u1..u3 = forces on masses 3, 6 and 9 [N].  Spring i joins mass i - 1 and mass i (mass 0 and
mass 10 are the walls, d_0 = d_10 = 0) with the force k e + k3 e^3 at the elongation e = d_i - d_(i-1),
and each mass has viscous damping c to the ground:
  m d_i'' = F(d_(i+1) - d_i) - F(d_i - d_(i-1)) - c d_i' + (u_j on masses 3, 6, 9)
Constraints: |u| <= 1 N; the displacements of masses 1..9 within +-0.5 m (the path).
"""
import math

import sympy as sp

from codegen.spec import ModelSpec

MASSES = 9
ACTUATED = (3, 6, 9)

#: Weights of the stage cost (diagonals of Q, R) and an initial state of the shipped closed-loop tests and
#: terminal-set benchmark (tests/test_terminal_nd.py, scripts/bench_terminal_set.py).
Q_DIAG = [1.0] * 18
R_DIAG = [1.0] * 3
X0 = [round(0.2 * math.sin(i), 6) for i in range(1, 10)] + [0.0] * 9


def spec() -> ModelSpec:
    d = list(sp.symbols(f"x1:{MASSES + 1}", real=True))
    v = list(sp.symbols(f"x{MASSES + 1}:{2 * MASSES + 1}", real=True))
    u = list(sp.symbols(f"u1:{len(ACTUATED) + 1}", real=True))
    m, k, k3, c = sp.symbols("m k k3 c", positive=True)

    def force(e):
        return k * e + k3 * e ** 3

    ext = [0] + d + [0]
    rhs = list(v)
    for i in range(1, MASSES + 1):
        acc = force(ext[i + 1] - ext[i]) - force(ext[i] - ext[i - 1]) - c * v[i - 1]
        if i in ACTUATED:
            acc += u[ACTUATED.index(i)]
        rhs.append(acc / m)
    units = {f"x{i}": "m" for i in range(1, MASSES + 1)}
    units.update({f"x{i}": "m/s" for i in range(MASSES + 1, 2 * MASSES + 1)})
    units.update({f"u{j}": "N" for j in range(1, len(ACTUATED) + 1)})
    units.update({"m": "kg", "k": "N/m", "k3": "N/m^3", "c": "N s/m"})
    return ModelSpec(
        name="mass_chain",
        description="Nine masses on a line between two walls, hardening springs, forces on masses 3, 6, 9",
        states=d + v,
        inputs=u,
        params={m: 0.2, k: 1.0, k3: 4.0, c: 0.05},
        positive_params=("m", "k", "k3", "c"),
        rhs=rhs,
        input_bounds=([-1.0] * len(ACTUATED), [1.0] * len(ACTUATED)),
        path=d,
        path_bounds=([-0.5] * MASSES, [0.5] * MASSES),
        units=units,
    )
