"""`Model`: the NumPy-facing view of a generated kernel module plus its parameter values.

Arrays follow the convention ``x (..., nx)``, ``u (..., nu)``: leading dimensions broadcast
and are evaluated by the generated batch kernels (no Python loop over points).
"""
from __future__ import annotations

from enum import IntEnum
from types import ModuleType

import numpy as np

from rti_qih.validation import as_finite_array, finite_float


class OutputKind(IntEnum):
    """Least-squares output of the stage and terminal cost (the ``kind`` of the kernels).

    QUADRATIC:           y = (x, u), E uses y = x            (controller B, reference [6])
    FEEDBACK_LINEARISED: y = (Phi(x), v(x, u)), E uses Phi(x) (controller A, (22a), (22b))
    """

    QUADRATIC = 0
    FEEDBACK_LINEARISED = 1


class Model:
    """A model from ``codegen``: dimensions, parameters, bounds and vectorised kernels.

    Parameters are passed by name (``Model(kernels, m=1.2)``); unknown names, non-finite
    values and non-positive values of the spec's positive parameters raise ValueError.
    """

    def __init__(self, kernels: ModuleType, **params: float):
        self.kernels = kernels
        self._spec_source = None  # set by from_spec: the ModelSpec or spec file the kernels come from
        self.name: str = kernels.NAME
        self.nx: int = kernels.NX
        self.nu: int = kernels.NU
        self.nh: int = kernels.NH
        self.state_names: tuple = kernels.STATE_NAMES
        self.input_names: tuple = kernels.INPUT_NAMES
        self.units: dict = dict(kernels.UNITS)
        values = dict(zip(kernels.PARAM_NAMES, kernels.PARAM_DEFAULTS))
        unknown = sorted(set(params) - set(values))
        if unknown:
            raise ValueError(f"params: unknown parameter name(s) {unknown} for model {self.name!r}; "
                             f"expected some of {list(kernels.PARAM_NAMES)}")
        for key, val in params.items():
            val = finite_float(val, key)
            if key in kernels.POSITIVE_PARAMS and val <= 0.0:
                raise ValueError(f"{key}: expected a positive value, got {val}")
            values[key] = val
        self.params: dict = values
        self.p = np.array([values[k] for k in kernels.PARAM_NAMES], dtype=float)
        self.p.setflags(write=False)
        self.u_min = np.array(kernels.U_MIN, dtype=float)
        self.u_max = np.array(kernels.U_MAX, dtype=float)
        self.h_min = np.array(kernels.H_MIN, dtype=float)
        self.h_max = np.array(kernels.H_MAX, dtype=float)
        for arr in (self.u_min, self.u_max, self.h_min, self.h_max):
            arr.setflags(write=False)
        f0 = self.f(np.zeros(self.nx), np.zeros(self.nu))
        if np.max(np.abs(f0), initial=0.0) > 1e-12:
            raise ValueError(f"params: f(0, 0) = {f0} is not 0, the origin is not an equilibrium")

    @classmethod
    def from_spec(cls, spec_or_path, *, cache_dir=None, **params: float) -> "Model":
        """The model of a :class:`codegen.spec.ModelSpec` or of a ``.py`` file defining ``spec()``.

        The kernels are generated on first use and kept in a cache folder outside the package
        (``cache_dir``, else ``$RTI_QIH_CACHE_DIR``, else the platform's user cache folder, e.g.
        ``~/.cache/rti_qih``), keyed by the spec's source and the generator version; a cached model
        from a file loads without SymPy.  ``params`` override the spec's defaults by name.
        See ``codegen.kernel_cache``.
        """
        from codegen.kernel_cache import load_kernels

        kernels, source = load_kernels(spec_or_path, cache_dir)
        model = cls(kernels, **params)
        model._spec_source = source
        return model

    def symbolic_spec(self):
        """The :class:`codegen.spec.ModelSpec` the kernels were generated from (imports SymPy).

        Known for models from :meth:`from_spec` and for the shipped models; a spec file edited
        since the kernels were generated raises ValueError."""
        from pathlib import Path

        source = self._spec_source
        if source is None:
            from codegen.specs import SPECS

            if self.name in SPECS and self.kernels.__name__ == f"rti_qih.models.{self.name}_kernels":
                from codegen.generate import load_spec

                return load_spec(self.name)[0]
            raise ValueError(f"model {self.name!r}: its spec is unknown (build the model with Model.from_spec, "
                             "or pass the spec to the caller explicitly)")
        if isinstance(source, Path):
            from codegen.kernel_cache import cache_key, load_spec_file

            if not self.kernels.__name__.endswith(cache_key(source)[0]):
                raise ValueError(f"model {self.name!r}: {source} changed since its kernels were generated; "
                                 "build the model again with Model.from_spec")
            return load_spec_file(source)
        return source

    @property
    def has_feedback_linearisation(self) -> bool:
        """True when the spec provides the feedback-linearising map (controller A applies)."""
        return bool(self.kernels.HAS_FEEDBACK_LINEARISATION)

    def __repr__(self) -> str:
        return f"Model({self.name!r}, nx={self.nx}, nu={self.nu}, params={self.params})"

    # -- argument handling -------------------------------------------------------------
    def _batch(self, **arrays):
        """Validate named arrays, broadcast leading dims; return (lead shape, flat arrays)."""
        sizes = {"x": self.nx, "u": self.nu, "v": self.nu}
        checked = {k: as_finite_array(a, k, (..., sizes[k])) for k, a in arrays.items()}
        lead = np.broadcast_shapes(*(a.shape[:-1] for a in checked.values()))
        flat = [np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1]))
                for a in checked.values()]
        return lead, flat

    def kind(self, kind) -> int:
        """Validate an output kind (OutputKind or its name); FL kinds need the FL map."""
        try:
            k = OutputKind[kind.upper()] if isinstance(kind, str) else OutputKind(kind)
        except (KeyError, ValueError):
            raise ValueError(f"kind: expected one of {[k.name.lower() for k in OutputKind]}, got {kind!r}") from None
        if k == OutputKind.FEEDBACK_LINEARISED and not self.has_feedback_linearisation:
            raise ValueError(f"kind: model {self.name!r} has no feedback-linearising map")
        return int(k)

    # -- vectorised evaluation ---------------------------------------------------------
    def f(self, x, u) -> np.ndarray:
        """ODE right-hand side f(x, u) -> (..., nx)."""
        lead, (X, U) = self._batch(x=x, u=u)
        out = np.empty((X.shape[0], self.nx))
        self.kernels.f_batch(X, U, self.p, out)
        return out.reshape(lead + (self.nx,))

    def jacobians(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) = (df/dx (..., nx, nx), df/du (..., nx, nu)), exact."""
        lead, (X, U) = self._batch(x=x, u=u)
        n = X.shape[0]
        out, A, B = np.empty((n, self.nx)), np.empty((n, self.nx, self.nx)), np.empty((n, self.nx, self.nu))
        self.kernels.f_jac_batch(X, U, self.p, out, A, B)
        return A.reshape(lead + A.shape[1:]), B.reshape(lead + B.shape[1:])

    def path(self, x) -> np.ndarray:
        """Path-constraint functions h(x) -> (..., nh); bounds ``h_min``, ``h_max``."""
        lead, (X,) = self._batch(x=x)
        out = np.empty((X.shape[0], self.nh))
        self.kernels.path_batch(X, self.p, out)
        return out.reshape(lead + (self.nh,))

    def path_jacobian(self, x) -> np.ndarray:
        """dh/dx -> (..., nh, nx)."""
        lead, (X,) = self._batch(x=x)
        n = X.shape[0]
        out, dx = np.empty((n, self.nh)), np.empty((n, self.nh, self.nx))
        self.kernels.path_jac_batch(X, self.p, out, dx)
        return dx.reshape(lead + dx.shape[1:])

    def stage_output(self, x, u, kind) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least-squares stage output and Jacobians: (y (..., ny), dy/dx (..., ny, nx), dy/du (..., ny, nu)).

        With weight W = blkdiag(Q, R), the stage cost is F = y' W y ((22a) for the FL kind).
        """
        k = self.kind(kind)
        lead, (X, U) = self._batch(x=x, u=u)
        n, ny = X.shape[0], self.nx + self.nu
        y, dx, du = np.empty((n, ny)), np.empty((n, ny, self.nx)), np.empty((n, ny, self.nu))
        self.kernels.stage_output_jac_batch(k, X, U, self.p, y, dx, du)
        return y.reshape(lead + (ny,)), dx.reshape(lead + dx.shape[1:]), du.reshape(lead + du.shape[1:])

    def terminal_output(self, x, kind) -> tuple[np.ndarray, np.ndarray]:
        """Terminal output and Jacobian (y (..., nx), dy/dx (..., nx, nx)); E = y' P y, (22b)."""
        k = self.kind(kind)
        lead, (X,) = self._batch(x=x)
        n = X.shape[0]
        y, dx = np.empty((n, self.nx)), np.empty((n, self.nx, self.nx))
        self.kernels.terminal_output_jac_batch(k, X, self.p, y, dx)
        return y.reshape(lead + (self.nx,)), dx.reshape(lead + dx.shape[1:])

    def terminal_law(self, x, K, kind) -> np.ndarray:
        """Terminal feedback k(x) -> (..., nu): K x (quadratic) or u(x, K Phi(x)) (FL, (19))."""
        k = self.kind(kind)
        K = as_finite_array(K, "K", (self.nu, self.nx))
        lead, (X,) = self._batch(x=x)
        out = np.empty((X.shape[0], self.nu))
        self.kernels.terminal_law_batch(k, X, K, self.p, out)
        return out.reshape(lead + (self.nu,))

    def linear_z_system(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the feedback-linearised system zdot = A z + B v, (26); needs the FL map."""
        if not self.has_feedback_linearisation:
            raise ValueError(f"model {self.name!r} has no feedback-linearising map")
        A, B = np.empty((self.nx, self.nx)), np.empty((self.nx, self.nu))
        self.kernels.fl_linear(self.p, A, B)
        return A, B
