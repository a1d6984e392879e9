"""What :func:`optcal.doe.design` can be told: :class:`DesignSettings`, validated on construction.

Re-exported by :mod:`optcal.doe.pipeline` and :mod:`optcal.doe`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import _checks
from ..errors import OptcalError
from ..noise import NOISE_PRESETS, noise_levels, noise_ppm
from .size import DEFAULT_SETS, DEFAULT_THRESHOLD

__all__ = ["METHODS", "CERTIFICATE_MODES", "WEIGHTINGS", "DEFAULT_CERTIFICATE", "DEFAULT_N_VALIDATION", "MAX_TRIES",
           "MAX_SETS", "DesignSettings"]


METHODS = ("proposed", "detmax-o1", "random")


CERTIFICATE_MODES = ("full", "quick", "none")


WEIGHTINGS = ("sigma", "unweighted")


DEFAULT_CERTIFICATE = "quick"
"""The certificate mode of :func:`design` (``quick`` keeps the paper_4dof pipeline within a few seconds)."""


DEFAULT_N_VALIDATION = 200
"""Validation configurations sampled for criterion V when none are given."""


MAX_TRIES = 1000
"""Most initial-set tries of the exchange (each is a full exchange run)."""


MAX_SETS = 10_000
"""Most random sets per size in size selection."""


@dataclass(frozen=True, kw_only=True)
class DesignSettings:
    """Everything :func:`design` can be told, validated on construction (``replace`` makes variants).

    Attributes
    ----------
    n_poses : int or None         design size n (None: size selection)
    o1_min : float or None        O1ˢ (None: size selection; "proposed" only; 0 = no O1 constraint)
    method : {"proposed", "detmax-o1", "random"}
    shrink, polish : bool         the set-shrinking and IPOPT stages ("proposed" only)
    K : int                       window halvings per joint angle in set shrinking (≥ 1)
    n_tries : int                 initial-set tries, alternating incremental / decreasing (≥ 1)
    n_sets : int                  random sets per size in size selection (≥ 1)
    threshold : float             size-selection convergence tolerance (0 < threshold < 1)
    criterion : str or None       "O3", "D" (alias "O1"), "A", "V" in any case (None: the problem's
                                  ``design_criterion`` for "proposed", i.e. V unless its file asks for the
                                  paper's O3; D for "detmax-o1"; "detmax-o1" takes only D, "random" none)
    weighting : str or None       "sigma" | "unweighted": rows of the criterion's information matrix
                                  divided by the measurement σ, or not (None: unweighted for O3 and D,
                                  sigma for A and V)
    noise : str or None           noise preset giving the σ of σ weighting (None: the problem's ``design_noise``,
                                  "paper" (1e-6 m, 1e-3 rad) unless its file says e.g. "tracker";
                                  :data:`optcal.measurements.NOISE_PRESETS`)
    sigma_pos, sigma_rot : float  σ overrides [m], [rad] for σ weighting
    sigma_pos_ppm : float         distance-dependent position σ [ppm] for σ weighting (default: the
                                  ``noise`` preset's, 0 except ``tracker``: 5)
    validation : None, array (N_v, d) [rad] or str / Path
                                  criterion V's validation configurations: None samples
                                  ``n_validation`` of them (:func:`validation_configurations`, seeded by the
                                  design's seed); an array; or a CSV file in degrees (as ``--configs``)
    n_validation : int            size of the sample (≥ 1)
    certificate : {"full", "quick", "none"}
                                  the optimality certificate (:func:`optcal.doe.certify`): short or long
                                  relaxed-design runs, or none
    ipopt_options : dict          extra IPOPT options for the polish (e.g. ``{"max_iter": 500}``; names
                                  with or without the ``ipopt.`` prefix; each is tried on IPOPT when the
                                  settings are made, a refused one is an OptcalError)
    progress : bool               progress bars on stderr (the CLI sets it on a terminal only)
    min_separation : float or None  smallest Euclidean joint-space distance between two configurations
                                  [rad, m] kept by every stage; None: the problem cell's
                                  ``min_separation``, else :data:`optcal.cell.DEFAULT_MIN_SEPARATION` (5°)
    replicates : bool             allow repeated configurations (min_separation 0)
    screen_above : int or None    pools of more candidates than this are screened (default 300 000;
                                  None: never): the exchange tries run on a seeded random sub-sample of
                                  ``screen_size`` candidates, then one exchange over the whole pool starts
                                  from the best design found (``stages.exchange.screening`` reports it)
    screen_size : int             the sub-sample size of screening (default 100 000)
    """

    n_poses: int | None = None
    o1_min: float | None = None
    method: str = "proposed"
    shrink: bool = True
    polish: bool = True
    K: int = 4
    n_tries: int = 6
    n_sets: int = DEFAULT_SETS
    threshold: float = DEFAULT_THRESHOLD
    criterion: str | None = None
    weighting: str | None = None
    noise: str | None = None
    sigma_pos: float | None = None
    sigma_rot: float | None = None
    sigma_pos_ppm: float | None = None
    validation: object = None
    n_validation: int = DEFAULT_N_VALIDATION
    certificate: str = DEFAULT_CERTIFICATE
    ipopt_options: dict = field(default_factory=dict)
    progress: bool = False
    min_separation: float | None = None
    replicates: bool = False
    screen_above: int | None = 300_000
    screen_size: int = 100_000

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        set_("method", _checks.choice(self.method, METHODS, "method"))
        if self.n_poses is not None:
            set_("n_poses", _checks.whole(self.n_poses, "n_poses (the number of configurations)", minimum=1))
        if self.o1_min is not None:
            set_("o1_min", _checks.non_negative(self.o1_min, "O1_min"))
        set_("K", _checks.whole(self.K, "K (window halvings in set shrinking)", minimum=1))
        set_("n_tries", _checks.whole(self.n_tries, "n_tries (initial-set tries)", minimum=1, maximum=MAX_TRIES))
        set_("n_sets", _checks.whole(self.n_sets, "n_sets (random sets per size)", minimum=1, maximum=MAX_SETS))
        if self.screen_above is not None:
            set_("screen_above", _checks.whole(self.screen_above, "screen_above (pool size)", minimum=1))
        set_("screen_size", _checks.whole(self.screen_size, "screen_size (screening sub-sample)", minimum=100))
        threshold = _checks.finite(self.threshold, "threshold")
        if not 0 < threshold < 1:
            raise OptcalError(f"threshold must be between 0 and 1, got {threshold:g}")
        set_("threshold", threshold)
        set_("certificate", _checks.choice(self.certificate, CERTIFICATE_MODES, "certificate mode"))
        if self.noise is not None:   # None: the problem's design_noise (for_problem)
            set_("noise", _checks.choice(self.noise, tuple(NOISE_PRESETS), "noise preset"))   # as identify checks it
        for key in ("sigma_pos", "sigma_rot", "sigma_pos_ppm"):
            if getattr(self, key) is not None:
                set_(key, _checks.non_negative(getattr(self, key), key))
        if self.min_separation is not None:
            set_("min_separation", _checks.non_negative(self.min_separation, "min_separation [rad, m]"))
        self._check_criterion(set_)
        for flag in ("shrink", "polish", "progress", "replicates"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise OptcalError(f"{flag} must be True or False, got {getattr(self, flag)!r}")
        if not isinstance(self.ipopt_options, dict) or not all(isinstance(k, str) for k in self.ipopt_options):
            raise OptcalError(f"ipopt_options must be a dict of IPOPT option names to values, got {self.ipopt_options!r}")
        from .. import _ipopt

        _ipopt.user_options(self.ipopt_options)   # each option tried on IPOPT now, not after the exchange
        set_("ipopt_options", dict(self.ipopt_options))

    def _check_criterion(self, set_):
        from .criteria import criterion_name

        if self.criterion is not None:
            set_("criterion", criterion_name(self.criterion))
        if self.weighting is not None:
            set_("weighting", _checks.choice(self.weighting, WEIGHTINGS, "weighting"))
        set_("n_validation", _checks.whole(self.n_validation, "n_validation (validation configurations)", minimum=1))
        if self.method == "random":
            given = [k for k in ("criterion", "weighting", "validation") if getattr(self, k) is not None]
            if given:
                raise OptcalError(f"method 'random' has no criterion, so {' and '.join(given)} cannot be given "
                                  f"(use method 'proposed' or 'detmax-o1')")
        if self.method == "detmax-o1" and self.criterion not in (None, "D"):
            raise OptcalError(f"method 'detmax-o1' maximises O1 (criterion D), not {self.criterion}; for criterion "
                              f"{self.criterion} use method 'proposed' (o1_min=0 for no O1 constraint)")
        if self.validation is not None:
            if self.resolved_criterion() not in (None, "V"):  # None: the problem's, checked by for_problem
                raise OptcalError(f"validation configurations are used by criterion V only, not by "
                                  f"{self.resolved_criterion()}")
            if isinstance(self.validation, (str, Path)):
                set_("validation", str(self.validation))
            else:
                try:
                    v = np.array(self.validation, dtype=float)
                except (TypeError, ValueError):
                    raise OptcalError("validation must be a CSV path or an array of configurations (N_v, d) [rad]") from None
                if v.ndim != 2 or v.shape[0] < 1 or not np.all(np.isfinite(v)):
                    raise OptcalError(f"validation configurations must be a non-empty (N_v, d) array of finite "
                                      f"joint values [rad], got shape {v.shape}")
                v.setflags(write=False)
                set_("validation", v)
        if self.resolved_weighting() == "sigma":
            self.sigma()  # validates the noise preset and σ
            self.sigma_ppm()

    def for_problem(self, problem):
        """These settings with ``problem``'s defaults filled in: its ``design_criterion`` when method "proposed"
        has no criterion, its ``design_noise`` when no noise preset is given (validated again)."""
        changes = {}
        if self.criterion is None and self.method == "proposed":
            changes["criterion"] = problem.design_criterion
        if self.noise is None:
            changes["noise"] = problem.design_noise
        return self.replace(**changes) if changes else self

    def resolved_criterion(self):
        """The criterion the design maximises: the given one, else D ("detmax-o1"); None for "random", and for
        "proposed" before :meth:`for_problem` gives it the problem's ``design_criterion``."""
        if self.criterion is not None:
            return self.criterion
        return {"detmax-o1": "D"}.get(self.method)

    def resolved_weighting(self):
        """"sigma" or "unweighted" (None for "random"): the given one, else unweighted for O3 and D, sigma for A and V."""
        crit = self.resolved_criterion()
        if crit is None:
            return None
        if self.weighting is not None:
            return self.weighting
        return "sigma" if crit in ("A", "V") else "unweighted"

    def sigma(self):
        """(σ_pos [m], σ_rot [rad]) of σ weighting: the ``noise`` preset's, overridden by ``sigma_pos``/``sigma_rot``."""
        s_pos, s_rot, _ = noise_levels(self.noise or "paper", self.sigma_pos, self.sigma_rot)
        if not (s_pos > 0 and s_rot > 0):
            raise OptcalError(f"sigma weighting needs positive standard deviations; noise {self.noise!r} gives "
                              f"sigma_pos = {s_pos:g} m, sigma_rot = {s_rot:g} rad")
        return s_pos, s_rot

    def sigma_ppm(self):
        """The distance-dependent position σ [ppm] of σ weighting: ``sigma_pos_ppm``, else the ``noise`` preset's."""
        return noise_ppm(self.noise or "paper", self.sigma_pos_ppm)

    def row_weights(self, problem):
        """The :class:`optcal.doe.RowWeights` of σ weighting for ``problem`` (None when unweighted)."""
        from .criteria import RowWeights

        if self.resolved_weighting() != "sigma":
            return None
        s_pos, s_rot = self.sigma()
        return RowWeights(s_pos, s_rot, self.sigma_ppm(), problem.n_rows)

    def replace(self, **changes):
        """A validated copy with some settings changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self):
        out = dataclasses.asdict(self)
        v = self.validation
        if isinstance(v, np.ndarray):
            out["validation"] = {"configurations": int(v.shape[0]), "given": "array"}
        return out

    def separation(self, problem):
        """The minimum separation [rad, m] this design keeps for ``problem`` (0 with ``replicates``)."""
        from ..cell import DEFAULT_MIN_SEPARATION

        if self.replicates:
            return 0.0
        if self.min_separation is not None:
            return self.min_separation
        cell = getattr(problem, "cell", None)
        if cell is not None and cell.min_separation is not None:
            return cell.min_separation
        return DEFAULT_MIN_SEPARATION
