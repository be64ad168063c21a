"""The Monte-Carlo experiment of the paper's §6 (Fig. 2), and Figs. 1 and 2.

For each noise level σ (pixels) and each trial, :func:`sim3fit.experiments.simulation.simulate_trial` measures
the grid by stereo before and after the true similarity; every method is applied to the *same*
noisy data (a paired comparison), and the errors of eq. (34) are accumulated:

* δΩ: the rotation angle of R̂·R̄ᵀ (degrees), E_R = sqrt(mean δΩ²);
* δt = t̂ − t̄, E_t = sqrt(mean ‖δt‖²);
* δs = ŝ − s̄, E_s = sqrt(mean δs²).

Next to them is the KCR lower bound (docs/errata.md): ε²·H̄⁻¹ with H̄ the Gauss–Newton Hessian (30) at
the true points, their covariances and the true similarity. The data covariance is σ²·V0, so
ε = σ, and to first order E[δΩ²] = tr of the ω block (δΩ = ‖ω‖), E[‖δt‖²] = tr of the t block and
E[δs²] = the s entry. The bound is therefore σ·sqrt(trace of the block), linear in σ.

Reproducibility: trial k of noise level number i draws its noise from
``np.random.SeedSequence(seed, spawn_key=(i, k))``, which is the same generator as
``SeedSequence(seed).spawn(n_sigmas)[i].spawn(trials)[k]``. The data of a trial therefore depend
on (seed, i, k) only, not on the number of workers, the chunking, or the number of trials.

Matplotlib is imported only inside the plotting functions (``pip install sim3fit[plot]``), which
draw on an Agg canvas without touching pyplot's global state.
"""

from __future__ import annotations

import csv
import importlib
import json
import math
import multiprocessing
import os
import sys
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from ..fit import METHODS, fit_similarity, kcr_bound
from .._arrays import read_only as _ro
from .simulation import (StereoScene, covariance_model, default_scene, simulate_trial, true_covariances,
                         true_image_points, true_points)
from ..transform import rotation_angle

__all__ = [
    "Fig2Result",
    "run_fig2",
    "print_progress",
    "TqdmProgress",
    "plot_fig1",
    "plot_fig2",
    "fig2_kcr_per_unit_sigma",
    "trial_rng",
    "METHOD_LABELS",
    "DEFAULT_METHODS",
    "PAPER_METHODS",
    "VARIANTS",
]

#: The paper's numbering of the three methods of §6, used in tables and legends, and the two
#: variants of Method 3 beyond the paper (issue 16): the covariances re-evaluated at the fit's
#: estimates of the true points (fit_similarity(covariance_model=...)), and the oracle that is
#: given the covariances at the true points (unavailable in practice: the reference).
METHOD_LABELS = {"isotropic": "1 isotropic", "ml-rotation": "2 ML rotation", "ml": "3 ML similarity",
                 "ml-reevaluated": "3r ML, covariances re-evaluated",
                 "ml-oracle": "3o ML, true covariances (oracle)"}
#: Methods of the experiment beyond fit_similarity's: Method 3 with other covariances.
VARIANTS = ("ml-reevaluated", "ml-oracle")
PAPER_METHODS = ("isotropic", "ml-rotation", "ml")
DEFAULT_METHODS = PAPER_METHODS + VARIANTS
QUANTITIES = ("R", "t", "s")  # E_R [deg], E_t [world units], E_s [1]

_BACKENDS = ("thread", "process")
# Processes: a trial spends ~97 % of its time in numpy calls on tiny arrays (triangulation,
# Method 1's covariance) that hold the GIL; only the LM kernel releases it. On the 2-core machine
# two threads were slower than one, two processes 1.5–1.9× faster (docs/fig2.md).
_DEFAULT_BACKEND = "process"
# With workers=None, runs with fewer trials than this stay in the calling thread: starting the
# process pool costs ~0.6–1.2 s, what about 500 trials gain from a second core.
_AUTO_SERIAL_BELOW = 1000


# ---------------------------------------------------------------------------------------------
# One trial
# ---------------------------------------------------------------------------------------------
def trial_rng(seed: int, sigma_index: int, trial: int) -> np.random.Generator:
    """The generator of trial `trial` at noise level number `sigma_index` (see module docs)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(sigma_index, trial)))


def _fit_variant(method, src, dst, src_cov0, dst_cov0, context):
    """One method of the experiment on one trial's data (context: the scene's covariance model
    and its covariances at the true points)."""
    if method == "ml-reevaluated":
        return fit_similarity(src, dst, src_cov0, dst_cov0, covariance_model=context["model"])
    if method == "ml-oracle":
        return fit_similarity(src, dst, *context["true_covariances"])
    # cov0 is V0 per unit σ; the estimators need the covariances only up to scale.
    return fit_similarity(src, dst, src_cov0, dst_cov0, method=method)


def _trial_context(scene, methods):
    return {"model": covariance_model(scene) if "ml-reevaluated" in methods else None,
            "true_covariances": true_covariances(scene) if "ml-oracle" in methods else None}


def _trial_errors(scene, sigma, rng, methods, R_true, t_true, s_true, context=None):
    """(δΩ [deg], ‖δt‖, δs) per method for one noisy measurement, the converged flags and the
    rounds of re-evaluation ("ml-reevaluated"; 0 without it)."""
    context = _trial_context(scene, methods) if context is None else context
    src, dst, src_cov0, dst_cov0 = simulate_trial(scene, sigma, rng)
    err = np.empty((len(methods), 3))
    conv = np.empty(len(methods), dtype=bool)
    rounds = 0
    for j, m in enumerate(methods):
        f = _fit_variant(m, src, dst, src_cov0, dst_cov0, context)
        rounds = max(rounds, f.reevaluations)
        err[j, 0] = math.degrees(rotation_angle(f.R @ R_true.T))   # δΩ of eq. (34)
        err[j, 1] = float(np.linalg.norm(f.t - t_true))
        err[j, 2] = f.s - s_true                                      # signed: bias is visible
        conv[j] = f.converged
    return err, conv, rounds


def _run_chunk(scene, sigmas, seed, methods, i, k0, k1):
    """Trials k0..k1-1 at noise level number i; module level so that processes can run it."""
    R_true = np.array(scene.R_true)
    t_true = np.array(scene.t_true)
    s_true = scene.s_true
    context = _trial_context(scene, methods)
    err = np.empty((k1 - k0, len(methods), 3))
    conv = np.empty((k1 - k0, len(methods)), dtype=bool)
    rounds = np.zeros(k1 - k0, dtype=np.int64)
    for k in range(k0, k1):
        err[k - k0], conv[k - k0], rounds[k - k0] = _trial_errors(
            scene, sigmas[i], trial_rng(seed, i, k), methods, R_true, t_true, s_true, context)
    return i, k0, k1, err, conv, rounds


# ---------------------------------------------------------------------------------------------
# The result
# ---------------------------------------------------------------------------------------------
def _json_clean(v):
    """NaN/Inf → None, so that the dictionary is strict JSON."""
    if isinstance(v, dict):
        return {k: _json_clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _nan(a):
    """Inverse of _json_clean for numeric arrays: None → NaN."""
    return np.array(a, dtype=float) if a is not None else None


@dataclass(frozen=True, eq=False)
class Fig2Result:
    """Result of :func:`run_fig2` (immutable; arrays are read-only).

    Attributes
    ----------
    sigmas : (S,) ndarray
        Noise levels σ in pixels.
    methods : tuple of str
        Methods that were run, in order (``fit_similarity`` names); skipped ones are not here.
    trials : int
        Trials per σ.
    seed : int
    rms : (S, M, 3) ndarray
        E_R [degrees], E_t [world units], E_s of eq. (34), per σ and method.
    kcr : (S, 3) ndarray
        The KCR bound on (E_R [degrees], E_t, E_s): σ·sqrt(trace of the block of H̄⁻¹).
    not_converged : (S, M) ndarray of int
        Trials whose fit reported ``converged=False`` (they are included in the RMS).
    errors : (S, M, trials, 3) ndarray or None
        Per-trial (δΩ [deg], ‖δt‖, δs); None when read back from a file written without them.
    reevaluations : (S, trials) ndarray of int or None
        Rounds of covariance re-evaluation of "ml-reevaluated" per trial (None without it or
        without per-trial data).
    skipped : tuple of (method, reason)
        Requested methods that are not available (they raised NotImplementedError).
    scene : StereoScene
    elapsed : float
        Wall-clock seconds of the trials (excluding set-up).
    workers : int
    backend : str
        "thread" or "process" ("serial" when workers == 1).
    """

    sigmas: np.ndarray
    methods: tuple
    trials: int
    seed: int
    rms: np.ndarray
    kcr: np.ndarray
    not_converged: np.ndarray
    errors: np.ndarray = field(default=None, repr=False)
    skipped: tuple = ()
    scene: StereoScene = field(default_factory=default_scene, repr=False)
    elapsed: float = float("nan")
    workers: int = 1
    backend: str = "serial"
    reevaluations: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "sigmas", _ro(self.sigmas))
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "rms", _ro(self.rms))
        object.__setattr__(self, "kcr", _ro(self.kcr))
        object.__setattr__(self, "not_converged", _ro(self.not_converged, int))
        if self.errors is not None:
            object.__setattr__(self, "errors", _ro(self.errors))
        if self.reevaluations is not None:
            object.__setattr__(self, "reevaluations", _ro(self.reevaluations, int))
        object.__setattr__(self, "skipped", tuple((str(m), str(r)) for m, r in self.skipped))
        S, M = len(self.sigmas), len(self.methods)
        if self.rms.shape != (S, M, 3) or self.kcr.shape != (S, 3) or \
                self.not_converged.shape != (S, M):
            raise ValueError("Fig2Result: inconsistent array shapes")
        if self.errors is not None and self.errors.shape != (S, M, self.trials, 3):
            raise ValueError("Fig2Result: errors must have shape (sigmas, methods, trials, 3)")

    # --- convenient views ------------------------------------------------------------------
    def _col(self, a, method):
        return a[:, self.methods.index(method)]

    @property
    def E_R(self) -> np.ndarray:
        """(S, M) RMS rotation error in degrees."""
        return self.rms[:, :, 0]

    @property
    def E_t(self) -> np.ndarray:
        return self.rms[:, :, 1]

    @property
    def E_s(self) -> np.ndarray:
        return self.rms[:, :, 2]

    @property
    def kcr_R(self) -> np.ndarray:
        """(S,) KCR bound of E_R in degrees."""
        return self.kcr[:, 0]

    @property
    def kcr_t(self) -> np.ndarray:
        return self.kcr[:, 1]

    @property
    def kcr_s(self) -> np.ndarray:
        return self.kcr[:, 2]

    @property
    def ratios(self) -> np.ndarray:
        """(S, M, 3) E / KCR bound for (R, t, s); NaN at σ = 0."""
        with np.errstate(invalid="ignore", divide="ignore"):
            r = self.rms / self.kcr[:, None, :]
        r[~(self.kcr[:, None, :] > 0).repeat(len(self.methods), axis=1)] = np.nan
        return _ro(r)

    @property
    def rms_standard_error(self) -> np.ndarray | None:
        """(S, M, 3) Monte-Carlo standard error of each RMS (delta method on the mean square:
        SE(E) = SD(e²)/(2·E·sqrt(n))); None without per-trial errors."""
        if self.errors is None:
            return None
        sq = self.errors ** 2
        n = self.trials
        sd = sq.std(axis=2, ddof=1) if n > 1 else np.full(self.rms.shape, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            return _ro(sd / (2.0 * self.rms * math.sqrt(n)))

    def paired(self, method: str, baseline: str = "ml") -> tuple[np.ndarray, np.ndarray] | None:
        """The paired comparison of two methods over the same trials: (S, 3) ratios
        E(method)/E(baseline), and (S, 3) z-scores of the mean difference of the squared errors
        (mean(e_m² − e_b²) / its standard error; below about −2: the method is significantly
        better, above +2 significantly worse). None without per-trial errors."""
        if self.errors is None:
            return None
        a = self.errors[:, self.methods.index(method)] ** 2
        b = self.errors[:, self.methods.index(baseline)] ** 2
        d = a - b
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.sqrt(a.mean(axis=1) / b.mean(axis=1))
            se = d.std(axis=1, ddof=1) / math.sqrt(self.trials) if self.trials > 1 else np.nan
            z = np.where(d.mean(axis=1) == 0, 0.0, d.mean(axis=1) / se)
        return _ro(ratio), _ro(z)

    def method_rms(self, method: str) -> np.ndarray:
        """(S, 3) E_R, E_t, E_s of one method."""
        return self._col(self.rms, method)

    def method_ratios(self, method: str) -> np.ndarray:
        """(S, 3) ratios to the KCR bound of one method."""
        return self._col(self.ratios, method)

    # --- export ----------------------------------------------------------------------------
    def rows(self) -> list[dict]:
        """One dictionary per (σ, method): the CSV rows."""
        se = self.rms_standard_error
        ratios = self.ratios
        out = []
        for i, sg in enumerate(self.sigmas):
            for j, m in enumerate(self.methods):
                row = {"sigma": float(sg), "method": m, "label": METHOD_LABELS.get(m, m),
                       "trials": self.trials}
                for q, name in enumerate(("E_R_deg", "E_t", "E_s")):
                    row[name] = float(self.rms[i, j, q])
                for q, name in enumerate(("se_E_R_deg", "se_E_t", "se_E_s")):
                    row[name] = float(se[i, j, q]) if se is not None else float("nan")
                for q, name in enumerate(("kcr_R_deg", "kcr_t", "kcr_s")):
                    row[name] = float(self.kcr[i, q])
                for q, name in enumerate(("ratio_R", "ratio_t", "ratio_s")):
                    row[name] = float(ratios[i, j, q])
                row["not_converged"] = int(self.not_converged[i, j])
                out.append(row)
        return out

    def to_csv(self, path) -> None:
        """Write :meth:`rows` as CSV (one line per σ and method; floats with 17 digits)."""
        rows = self.rows()
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
            w.writeheader()
            for r in rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})

    def to_dict(self, include_trials: bool = False) -> dict:
        """JSON-ready dictionary; the per-trial errors only with ``include_trials``."""
        d = {
            "experiment": "Hara, Niitsuma, Kanatani (2011), section 6, Fig. 2; errors of eq. (34)",
            "sigmas": self.sigmas.tolist(),
            "methods": list(self.methods),
            "labels": [METHOD_LABELS.get(m, m) for m in self.methods],
            "trials": self.trials,
            "seed": self.seed,
            "quantities": ["E_R_deg", "E_t", "E_s"],
            "rms": self.rms.tolist(),
            "kcr": self.kcr.tolist(),
            "ratios": self.ratios.tolist(),
            "not_converged": self.not_converged.tolist(),
            "skipped": [list(p) for p in self.skipped],
            "scene": asdict(self.scene),
            "elapsed_seconds": self.elapsed,
            "workers": self.workers,
            "backend": self.backend,
            "rows": self.rows(),
        }
        if include_trials and self.errors is not None:
            d["errors"] = self.errors.tolist()
        if include_trials and self.reevaluations is not None:
            d["reevaluations"] = self.reevaluations.tolist()
        return _json_clean(d)

    def to_json(self, path, include_trials: bool = False) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(include_trials), fh, indent=1, allow_nan=False)

    @classmethod
    def from_dict(cls, d: dict) -> "Fig2Result":
        """Inverse of :meth:`to_dict`."""
        names = {f.name for f in fields(StereoScene)}
        scene = StereoScene(**{k: (tuple(v) if isinstance(v, list) else v)
                               for k, v in d["scene"].items() if k in names})
        errors = d.get("errors")
        elapsed = d.get("elapsed_seconds")
        return cls(sigmas=d["sigmas"], methods=tuple(d["methods"]), trials=int(d["trials"]),
                   seed=int(d["seed"]), rms=_nan(d["rms"]), kcr=_nan(d["kcr"]),
                   not_converged=d["not_converged"], errors=_nan(errors),
                   skipped=tuple(tuple(p) for p in d.get("skipped", ())), scene=scene,
                   elapsed=float("nan") if elapsed is None else float(elapsed),
                   workers=int(d.get("workers", 1)), backend=d.get("backend", "serial"),
                   reevaluations=d.get("reevaluations"))

    @classmethod
    def from_json(cls, path) -> "Fig2Result":
        with open(path, encoding="utf-8") as fh:
            return cls.from_dict(json.load(fh))

    def table(self) -> str:
        """A readable text table: the RMS errors with the bound, then the ratios to the bound."""
        labels = [METHOD_LABELS.get(m, m) for m in self.methods]
        short = [lab.split()[0] for lab in labels]      # "1", "2", "3": the paper's numbering
        w = 10

        def header(extra):
            h1 = f"{'sigma':>6} "
            h2 = f"{'[px]':>6} "
            for name in ("E_R [deg]", "E_t", "E_s"):
                cols = [f"M{c}" for c in short] + ([extra] if extra else [])
                h1 += "| " + name.center(len(cols) * (w + 1) - 1) + " "
                h2 += "| " + " ".join(f"{c:>{w}}" for c in cols) + " "
            return [h1, h2, "-" * len(h2)]

        lines = [f"Fig. 2, eq. (34): RMS errors over {self.trials} trials per sigma (seed "
                 f"{self.seed}); methods " + ", ".join(f"M{l}" for l in labels)]
        lines += header("KCR")
        for i, sg in enumerate(self.sigmas):
            line = f"{sg:6.3g} "
            for q in range(3):
                vals = list(self.rms[i, :, q]) + [self.kcr[i, q]]
                line += "| " + " ".join(f"{v:{w}.4g}" for v in vals) + " "
            lines.append(line)
        ratios = self.ratios
        se = self.rms_standard_error
        lines += ["", "Ratio E / KCR bound (1 = the accuracy limit)"
                  + (", ± its Monte-Carlo standard error:" if se is not None else ":")]
        w_saved, w = w, (16 if se is not None else w)
        lines += header(None)
        for i, sg in enumerate(self.sigmas):
            line = f"{sg:6.3g} "
            for q in range(3):
                if se is None:
                    cells = [f"{v:{w}.4f}" for v in ratios[i, :, q]]
                else:
                    k = self.kcr[i, q]
                    cells = [f"{f'{v:.4f}±{e / k:.4f}' if k > 0 else 'nan':>{w}}"
                             for v, e in zip(ratios[i, :, q], se[i, :, q])]
                line += "| " + " ".join(cells) + " "
            lines.append(line)
        w = w_saved
        for base, label in (("ml", "M3"), ("ml-oracle", "M3o")):
            if "ml-reevaluated" not in self.methods or base not in self.methods or self.errors is None:
                continue
            ratio, z = self.paired("ml-reevaluated", base)
            lines += ["", f"Paired over the same trials, M3r against {label}: E(M3r)/E({label}) and the z-score of "
                      "the mean difference of squared errors (< -2: M3r significantly better, > +2: worse):"]
            for i, sg in enumerate(self.sigmas):
                line = f"{sg:6.3g} " + " ".join(f"| {n}: {ratio[i, q]:.4f} (z {z[i, q]:+.1f})"
                                                for q, n in enumerate(("E_R", "E_t", "E_s")))
                if self.reevaluations is not None and base == "ml":
                    rd = self.reevaluations[i]
                    line += f" | rounds: mean {rd.mean():.1f}, max {rd.max()}"
                lines.append(line)
        nc = self.not_converged
        lines.append("")
        if nc.any():
            for j, lab in enumerate(labels):
                if nc[:, j].any():
                    lines.append(f"not converged (M{lab}): " + ", ".join(
                        f"sigma {s:g}: {c}" for s, c in zip(self.sigmas, nc[:, j]) if c))
        else:
            lines.append("All fits converged.")
        for m, reason in self.skipped:
            lines.append(f"NOTE: method {METHOD_LABELS.get(m, m)!r} was not run: {reason}")
        if np.isfinite(self.elapsed):
            lines.append(f"{self.sigmas.size * self.trials} trials in {self.elapsed:.1f} s "
                         f"({self.backend}, {self.workers} worker(s))")
        return "\n".join(lines)

    def __str__(self):
        return self.table()


# ---------------------------------------------------------------------------------------------
# Running the experiment
# ---------------------------------------------------------------------------------------------
class TqdmProgress:
    """A progress callback for :func:`run_fig2` that draws a tqdm bar (on stderr by default).

    tqdm redraws in place on a terminal and writes sparse whole lines to a file or pipe
    (``mininterval``), so that a captured log does not fill up with carriage returns."""

    def __init__(self, file=None, desc="fig2", mininterval=None):
        self._file = sys.stderr if file is None else file
        self._desc = desc
        interactive = getattr(self._file, "isatty", lambda: False)()
        self._mininterval = (0.1 if interactive else 10.0) if mininterval is None else mininterval
        self._bar = None

    def __call__(self, done: int, total: int) -> None:
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(total=total, desc=self._desc, unit="trial", file=self._file,
                             mininterval=self._mininterval, dynamic_ncols=True)
        self._bar.update(done - self._bar.n)
        if done >= total:
            self._bar.close()


def print_progress(done: int, total: int, file=None) -> None:
    """Progress of :func:`run_fig2` through one tqdm bar per run (see :class:`TqdmProgress`)."""
    global _progress_bar
    if done == 0 or _progress_bar is None:
        _progress_bar = TqdmProgress(file=file)
    _progress_bar(done, total)
    if done >= total:
        _progress_bar = None


_progress_bar = None


def fig2_kcr_per_unit_sigma(scene: StereoScene) -> np.ndarray:
    """KCR bound per unit σ: (deg·sqrt(tr H̄⁻¹_ωω), sqrt(tr H̄⁻¹_tt), sqrt(H̄⁻¹_ss)).

    H̄⁻¹ is :func:`sim3fit.kcr_bound` at the true points, their covariances V0 (per unit σ, so
    ε = σ) and the true similarity."""
    src, _ = true_points(scene)
    src_cov0, dst_cov0 = true_covariances(scene)
    H = kcr_bound(src, src_cov0, dst_cov0, scene.similarity_true)
    return np.array([math.degrees(math.sqrt(np.trace(H[0:3, 0:3]))),
                     math.sqrt(np.trace(H[3:6, 3:6])),
                     math.sqrt(H[6, 6])])


def _check_methods(methods):
    if isinstance(methods, str):
        methods = (methods,)
    methods = tuple(methods)
    if not methods:
        raise ValueError("methods must not be empty")
    for m in methods:
        if m not in METHODS + VARIANTS:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS + VARIANTS}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods contains duplicates: {methods}")
    return methods


def _probe_methods(scene, sigmas, seed, methods):
    """Split methods into available ones and (method, reason) for those raising
    NotImplementedError, by fitting the data of trial 0 at the first σ."""
    src, dst, c1, c2 = simulate_trial(scene, sigmas[0], trial_rng(seed, 0, 0))
    ok, skipped = [], []
    context = _trial_context(scene, methods)
    for m in methods:
        try:
            _fit_variant(m, src, dst, c1, c2, context)
        except NotImplementedError as exc:
            skipped.append((m, str(exc)))
        else:
            ok.append(m)
    return tuple(ok), tuple(skipped)


def _make_executor(backend, workers):
    if backend == "thread":
        return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sim3fit-fig2")
    # forkserver, not fork: the children must not inherit a running OpenMP/BLAS thread pool from
    # a multi-threaded parent. Preloading this module in the server imports numpy/scipy once
    # instead of once per child.
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
    else:
        ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx)


def run_fig2(scene=None, sigmas=None, trials=None, seed=0, methods=DEFAULT_METHODS, workers=None,
             progress=None, *, backend=None, keep_trials=True) -> Fig2Result:
    """Run the Monte-Carlo experiment of §6 (the data of Fig. 2).

    Parameters
    ----------
    scene : StereoScene, optional
        Default :func:`sim3fit.experiments.simulation.default_scene`.
    sigmas : sequence of float, optional
        Noise levels in pixels; default ``scene.sigmas``.
    trials : int, optional
        Trials per σ; default ``scene.n_trials`` (1000, as in the paper).
    seed : int
        Non-negative; with (σ index, trial index) it fixes every trial's noise (module docs).
    methods : sequence of {"isotropic", "ml-rotation", "ml", "ml-reevaluated", "ml-oracle"}
        Methods 1, 2, 3 of §6 (PAPER_METHODS), and Method 3 with the covariances re-evaluated at
        its estimated true points and with the true-point covariances (the oracle; VARIANTS). A
        method that raises NotImplementedError is skipped with a RuntimeWarning and listed in
        ``result.skipped``.
    workers : int, optional
        Parallel workers. 1 runs in the calling thread. Default: the number of usable cores, or
        1 when there are fewer than 1000 trials in all (the pool would cost more than it saves).
    progress : callable(done, total) or None
        Called from the calling thread with the number of finished trials (e.g.
        :func:`print_progress`, a tqdm bar).
    backend : {"process", "thread"}, optional
        How several workers run; default processes (started by a forkserver, so a script that
        calls run_fig2 needs the usual ``if __name__ == "__main__":`` guard). Threads share the
        GIL, which the per-trial numpy work holds most of the time: they do not speed it up
        (docs/fig2.md has the measurement).
    keep_trials : bool
        Keep the per-trial errors in ``result.errors`` (S·M·trials·3 floats).

    Returns
    -------
    Fig2Result
    """
    scene = default_scene() if scene is None else scene
    if not isinstance(scene, StereoScene):
        raise ValueError(f"scene must be a StereoScene, got {type(scene).__name__}")
    sigmas = np.array(scene.sigmas if sigmas is None else sigmas, dtype=float).reshape(-1)
    if sigmas.size == 0 or not np.all(np.isfinite(sigmas)) or np.any(sigmas < 0):
        raise ValueError(f"sigmas must be a non-empty sequence of finite numbers >= 0, got {sigmas}")
    trials = scene.n_trials if trials is None else trials
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials < 1:
        raise ValueError(f"trials must be a positive integer, got {trials!r}")
    trials = int(trials)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    methods = _check_methods(methods)
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:
            workers = os.cpu_count() or 1
        if sigmas.size * trials < _AUTO_SERIAL_BELOW:
            workers = 1
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    workers = int(workers)
    backend = _DEFAULT_BACKEND if backend is None else backend
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if progress is not None and not callable(progress):
        raise ValueError("progress must be a callable(done, total) or None")

    # The probe runs every method once here, so that a missing one is reported before the pool starts.
    methods, skipped = _probe_methods(scene, sigmas, seed, methods)
    for m, reason in skipped:
        warnings.warn(f"run_fig2: method {m!r} ({METHOD_LABELS[m]}) skipped: {reason}",
                      RuntimeWarning, stacklevel=2)
    if not methods:
        raise NotImplementedError("run_fig2: none of the requested methods is available: "
                                  + "; ".join(r for _, r in skipped))
    kcr = sigmas[:, None] * fig2_kcr_per_unit_sigma(scene)[None, :]

    S, M, total = sigmas.size, len(methods), sigmas.size * trials
    errors = np.empty((S, M, trials, 3))
    conv = np.empty((S, M, trials), dtype=bool)
    rounds = np.zeros((S, trials), dtype=np.int64)
    # Chunks small enough for a live progress display and load balance, large enough that the
    # per-task overhead (pickling for processes) is negligible.
    chunk = max(1, min(50 if backend == "thread" else 200, math.ceil(total / (8 * workers))))
    tasks = [(i, k0, min(k0 + chunk, trials)) for i in range(S) for k0 in range(0, trials, chunk)]

    done = 0

    def store(res):
        nonlocal done
        i, k0, k1, err, cv, rd = res
        errors[i, :, k0:k1] = err.transpose(1, 0, 2)
        conv[i, :, k0:k1] = cv.T
        rounds[i, k0:k1] = rd
        done += k1 - k0
        if progress is not None:
            progress(done, total)

    if progress is not None:
        progress(0, total)
    t0 = time.perf_counter()
    sig = tuple(float(x) for x in sigmas)
    if workers == 1:
        backend = "serial"
        for task in tasks:
            store(_run_chunk(scene, sig, seed, methods, *task))
    else:
        with _make_executor(backend, workers) as ex:
            pending = {ex.submit(_run_chunk, scene, sig, seed, methods, *task) for task in tasks}
            try:
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        store(fut.result())
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    elapsed = time.perf_counter() - t0

    # Eq. (34); δΩ and ‖δt‖ are non-negative, δs is signed, all enter squared.
    rms = np.sqrt(np.mean(errors ** 2, axis=2))
    not_converged = (~conv).sum(axis=2)
    return Fig2Result(sigmas=sigmas, methods=methods, trials=trials, seed=seed, rms=rms, kcr=kcr,
                      not_converged=not_converged, errors=errors if keep_trials else None,
                      skipped=skipped, scene=scene, elapsed=elapsed, workers=workers,
                      backend=backend,
                      reevaluations=rounds if keep_trials and "ml-reevaluated" in methods else None)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def _mpl():
    """matplotlib's Figure and Agg canvas, imported on demand."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("plotting needs matplotlib: pip install sim3fit[plot]") from exc
    return Figure, FigureCanvasAgg


def _save(fig, canvas_cls, out_dir, stem):
    os.makedirs(out_dir, exist_ok=True)
    canvas_cls(fig)
    paths = []
    for ext in ("png", "svg"):
        p = os.path.join(out_dir, f"{stem}.{ext}")
        fig.savefig(p, dpi=150 if ext == "png" else None)
        paths.append(p)
    return tuple(paths)


# Method 1 widest and underneath: Method 2 keeps Method 1's scale, so in panel (c) their curves
# coincide and Method 1's must still show around Method 2's.
_STYLE = {"isotropic": dict(color="tab:red", marker="o", linewidth=3.2, markersize=8, zorder=2),
          "ml-rotation": dict(color="tab:blue", marker="s", linewidth=1.6, markersize=4.5, zorder=3),
          "ml": dict(color="tab:green", marker="^", linewidth=1.4, markersize=4.5, zorder=4),
          "ml-reevaluated": dict(color="tab:purple", marker="D", linewidth=1.2, markersize=4, zorder=6),
          "ml-oracle": dict(color="tab:gray", marker="", linestyle=":", linewidth=1.6, zorder=5)}


def plot_fig2(result: Fig2Result, out_dir) -> tuple:
    """Fig. 2: E_R [deg], E_t, E_s against σ, one line per method and the KCR bound (dashed).

    Writes ``fig2.png`` and ``fig2.svg`` into `out_dir` (created if needed); returns their paths.
    """
    if not isinstance(result, Fig2Result):
        raise ValueError(f"result must be a Fig2Result, got {type(result).__name__}")
    Figure, Canvas = _mpl()
    fig = Figure(figsize=(13.5, 4.2), layout="constrained")
    axes = fig.subplots(1, 3)
    titles = ("(a) rotation: $E_R$ [deg]", "(b) translation: $E_t$", "(c) scale: $E_s$")
    se = result.rms_standard_error
    for q, ax in enumerate(axes):
        for j, m in enumerate(result.methods):
            style = _STYLE.get(m, dict(linewidth=1.4, markersize=4.5))
            ax.plot(result.sigmas, result.rms[:, j, q], label=METHOD_LABELS.get(m, m), **style)
            if se is not None:  # ±2 Monte-Carlo standard errors of each RMS, as a band
                ax.fill_between(result.sigmas, result.rms[:, j, q] - 2 * se[:, j, q],
                                result.rms[:, j, q] + 2 * se[:, j, q], color=style.get("color", "k"),
                                alpha=0.18, linewidth=0, zorder=1)
        ax.plot(result.sigmas, result.kcr[:, q], "k--", linewidth=1.2, label="KCR lower bound",
                zorder=5)
        same = [(a, b) for a in range(len(result.methods)) for b in range(a + 1, len(result.methods))
                if np.array_equal(result.rms[:, a, q], result.rms[:, b, q])]
        if same:
            ax.text(0.97, 0.03, "; ".join(
                f"{METHOD_LABELS.get(result.methods[a], '?').split()[0]} and "
                f"{METHOD_LABELS.get(result.methods[b], '?').split()[0]} coincide"
                for a, b in same), transform=ax.transAxes, ha="right", va="bottom", fontsize=9)
        ax.set_title(titles[q])
        ax.set_xlabel(r"$\sigma$ [pixels]")
        ax.set_xlim(0, result.sigmas.max() * 1.03 if result.sigmas.max() > 0 else 1)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=9)
    note = f"{result.trials} trials per $\\sigma$, seed {result.seed}"
    if se is not None:
        note += "; bands: ±2 Monte-Carlo standard errors"
    if result.skipped:
        note += "; not run: " + ", ".join(METHOD_LABELS.get(m, m) for m, _ in result.skipped)
    fig.suptitle("RMS errors of eq. (34) against image noise (Hara, Niitsuma, Kanatani 2011, "
                 "Fig. 2) — " + note, fontsize=10)
    return _save(fig, Canvas, out_dir, "fig2")


def _nice_factor(x):
    """Largest of 1, 2, 5, 10, 20, 50, ... not above x (at least 1)."""
    if not x >= 1:
        return 1
    e = 10 ** math.floor(math.log10(x))
    return max(m * e for m in (1, 2, 5) if m * e <= x)


def plot_fig1(scene=None, out_dir=".", sigma=1.0, exaggeration=None) -> tuple:
    """Fig. 1: the grid of both epochs in 3-D with error ellipsoids and the cameras (left), and
    the four stereo images (right).

    The ellipsoids are the 1-σ ellipsoids of σ²·V0 at the true points, magnified by
    `exaggeration` (default: the largest 1-2-5 factor, at least 1, that keeps the longest
    semi-axis within two grid steps); the factor is in the title. Writes ``fig1.png`` and ``fig1.svg``; returns their paths.
    """
    scene = default_scene() if scene is None else scene
    if not isinstance(scene, StereoScene):
        raise ValueError(f"scene must be a StereoScene, got {type(scene).__name__}")
    sigma = float(sigma)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite positive number, got {sigma}")
    Figure, Canvas = _mpl()
    importlib.import_module("mpl_toolkits.mplot3d")  # registers the 3-D projection (no name is used)

    pts = true_points(scene)
    covs = true_covariances(scene)
    lam_max = max(float(np.linalg.eigvalsh(c).max()) for c in covs)
    if exaggeration is None:
        # The longest semi-axis (along the line of sight) up to two grid steps: clearly
        # visible, while the lateral axes, ~15x shorter, keep neighbours apart.
        exaggeration = _nice_factor(2.0 * scene.grid_spacing / (sigma * math.sqrt(lam_max)))
    k = float(exaggeration)
    n = scene.grid_size

    # Plot frame: x right, depth z into the scene, "up" = −y (world y points down in the images).
    def view(P):
        P = np.asarray(P)
        return P[..., 0], P[..., 2], -P[..., 1]

    fig = Figure(figsize=(15, 6.5), layout="constrained")
    gs = fig.add_gridspec(2, 3, width_ratios=(1.5, 1, 1))
    ax = fig.add_subplot(gs[:, 0], projection="3d")
    colours = ("tab:blue", "tab:red")
    u_s, v_s = np.meshgrid(np.linspace(0, 2 * np.pi, 13), np.linspace(0, np.pi, 7))
    sphere = np.stack([np.cos(u_s) * np.sin(v_s), np.sin(u_s) * np.sin(v_s), np.cos(v_s)], -1)
    for e, (P, C) in enumerate(zip(pts, covs)):
        G = P.reshape(n, n, 3)
        for line in list(G) + list(G.transpose(1, 0, 2)):
            ax.plot(*view(line), color=colours[e], linewidth=0.8)
        for X, V in zip(P, C):
            w, U = np.linalg.eigh(sigma ** 2 * V)
            E = X + k * (sphere * np.sqrt(np.clip(w, 0, None))) @ U.T
            ax.plot_surface(*view(E), color=colours[e], alpha=0.6, linewidth=0, shade=True)
    W, H = scene.image_width, scene.image_height
    for c, cam in enumerate(scene.cameras):
        # A frustum 30 world units deep, through the image corners.
        depth = 30.0
        Kinv = np.linalg.inv(cam.K)
        corners = np.array([[0, 0, 1], [W, 0, 1], [W, H, 1], [0, H, 1]], float) @ Kinv.T
        corners = cam.center + depth * corners @ cam.R       # camera → world: Rᵀ·x
        for q in range(4):
            ax.plot(*view(np.array([cam.center, corners[q]])), color="k", linewidth=0.7)
            ax.plot(*view(np.array([corners[q], corners[(q + 1) % 4]])), color="k", linewidth=0.7)
        ax.text(*view(cam.center), f" camera {c + 1}", fontsize=8)
    allp = np.concatenate(list(pts) + [np.array([c.center for c in scene.cameras])])
    xs, ys, zs = view(allp)
    ax.set_box_aspect((np.ptp(xs), np.ptp(ys), np.ptp(zs)))
    ax.set_xlabel("x")
    ax.set_ylabel("z (depth)")
    ax.set_zlabel("−y (up)")
    ax.view_init(elev=20, azim=-60)
    ax.set_title(f"grid before (blue) and after (red) the similarity;\n1-σ error ellipsoids at "
                 f"σ = {sigma:g} px, magnified ×{k:g}", fontsize=10)

    img = true_image_points(scene)                               # (epoch, camera, N, 2)
    for e in range(2):
        for c in range(2):
            a = fig.add_subplot(gs[e, c + 1])
            G = img[e, c].reshape(n, n, 2)
            for line in list(G) + list(G.transpose(1, 0, 2)):
                a.plot(line[:, 0], line[:, 1], color=colours[e], linewidth=0.8)
            a.plot(G[..., 0].ravel(), G[..., 1].ravel(), ".", color=colours[e], markersize=2)
            a.set_xlim(0, W)
            a.set_ylim(H, 0)                                      # v grows downwards
            a.set_aspect("equal")
            a.set_xticks([0, W // 2, W])
            a.set_yticks([0, H // 2, H])
            a.set_title(f"camera {c + 1}, {'before' if e == 0 else 'after'} "
                        f"({W}×{H} px)", fontsize=9)
    fig.suptitle("Simulated stereo measurement of a curved grid (Hara, Niitsuma, Kanatani 2011, "
                 "Fig. 1; scene: sim3fit.experiments.simulation.StereoScene)", fontsize=10)
    return _save(fig, Canvas, out_dir, "fig1")
