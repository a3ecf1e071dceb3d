"""The models' one vocabulary: every other name of a model is derived from its :class:`ModelId`.

=====================  =============  ==========  =================  ========================
id (``results.json``)  short          trained by  stage folder       fed / feeds
=====================  =============  ==========  =================  ========================
``mle_forecaster``     ``mle``        ``mle``     mle_forecaster     feeds nom, cost and risk
``nom_planner``        ``nom``        ``nom``     nom_planner        fed mle_forecaster
``cost_planner``       ``cost``       ``game``    cost_planner       fed mle_forecaster
``adv_forecaster``     ``adv``        ``game``    game               feeds safe_planner
``safe_planner``       ``safe``       ``game``    game               fed adv_forecaster
``risk_mean_planner``  ``risk_mean``  ``game``    risk_mean_planner  fed mle_forecaster
``risk_cvar_planner``  ``risk_cvar``  ``game``    risk_cvar_planner  fed mle_forecaster
``risk_max_planner``   ``risk_max``   ``game``    risk_max_planner   fed mle_forecaster
=====================  =============  ==========  =================  ========================

The Cost-Planner is the paper's Eq. 3 with its cost term and no adversary: the Safe-Planner's loss, init
(the Nom-Planner), epochs, optimiser and selection rule, against the frozen MLE forecasts. It is the control
that tells what the adversary adds beyond a cost term, so it reads the game's section (``trained by``) but
has its own stage.

The three risk-aware planners (:data:`RISK_PLANNERS`) are the baselines a game over K-mode forecasts must
beat: each is the Cost-Planner's stage with its cost over the MLE-Forecaster's modes taken as the
expectation, CVaR or the worst mode (:mod:`gtfp.objectives.risk`), with no adversary. A run trains them only
with K > 1 modes, where they differ; with one mode each is the Cost-Planner itself.

The id keys ``results.json`` (``ade``, ``closed_loop``, ...), the short name labels a plan or a
forecast in the plan x forecast matrix (``cost[plan][forecast]``) and a trained policy
(``python -m gtfp.eval --policy safe``); "trained by" is the config section of its stage.

>>> ModelId.SAFE_PLANNER.short, ModelId.SAFE_PLANNER.forecaster, ModelId.SAFE_PLANNER.section
('safe', <ModelId.ADV_FORECASTER: 'adv_forecaster'>, 'game')
>>> ModelId.from_short("nom") is ModelId.NOM_PLANNER, ModelId("nom_planner") == "nom_planner"
(True, True)
"""
from __future__ import annotations

import enum

__all__ = ["FORECASTERS", "FORECASTS", "MODELS", "ModelId", "PLANNERS", "PLANS", "RISK_PLANNERS"]


class ModelId(str, enum.Enum):
    """One of the models; equal to (and formatted as) its id string."""

    MLE_FORECASTER = "mle_forecaster"
    ADV_FORECASTER = "adv_forecaster"
    NOM_PLANNER = "nom_planner"
    COST_PLANNER = "cost_planner"
    SAFE_PLANNER = "safe_planner"
    RISK_MEAN_PLANNER = "risk_mean_planner"
    RISK_CVAR_PLANNER = "risk_cvar_planner"
    RISK_MAX_PLANNER = "risk_max_planner"

    def __str__(self) -> str:
        return self.value

    @property
    def short(self) -> str:
        """``mle`` / ``adv`` / ``nom`` / ``cost`` / ``safe`` / ``risk_mean`` / ...: its label in the plan x forecast
        matrix and as a policy."""
        return self.value.rsplit("_", 1)[0]

    @property
    def is_planner(self) -> bool:
        return self.value.endswith("_planner")

    @property
    def forecaster(self) -> ModelId:
        """The forecaster a planner plans on (itself for a forecaster)."""
        if self is ModelId.SAFE_PLANNER:
            return ModelId.ADV_FORECASTER
        return ModelId.MLE_FORECASTER if self.is_planner else self

    @property
    def adversarial(self) -> bool:
        """Trained in the game (the Adv-Forecaster and the Safe-Planner)."""
        return self in (ModelId.ADV_FORECASTER, ModelId.SAFE_PLANNER)

    @property
    def risk(self) -> str | None:
        """A risk-aware planner's risk over the modes (``mean`` / ``cvar`` / ``max``); None for the others."""
        return self.short.removeprefix("risk_") if self in RISK_PLANNERS else None

    @property
    def section(self) -> str:
        """The config section of the stage that trains it: ``mle``, ``nom`` or ``game`` (the Cost-Planner's and the
        risk-aware planners' too)."""
        return self.short if self in (ModelId.MLE_FORECASTER, ModelId.NOM_PLANNER) else "game"

    @property
    def stage(self) -> str:
        """The folder of that stage in a seed's run folder: ``mle_forecaster``, ``nom_planner``, ``cost_planner`` or
        ``game``."""
        return "game" if self.adversarial else self.value

    @property
    def label(self) -> str:
        """The paper's name: ``MLE-Forecaster``, ``Safe-Planner``, ..., ``Risk-CVaR-Planner``."""
        words = {"mle": "MLE", "cvar": "CVaR"}
        return "-".join(words.get(w, w.capitalize()) for w in self.value.split("_"))

    @classmethod
    def from_short(cls, short: str) -> ModelId:
        """The model whose :attr:`short` name is ``short``."""
        for model in cls:
            if model.short == short:
                return model
        raise ValueError(f"no model is called {short!r}; the short names are {[m.short for m in cls]}")


MODELS = (ModelId.MLE_FORECASTER, ModelId.ADV_FORECASTER, ModelId.NOM_PLANNER, ModelId.COST_PLANNER,
          ModelId.SAFE_PLANNER)
"""The five every run trains, in report order."""
FORECASTERS = (ModelId.MLE_FORECASTER, ModelId.ADV_FORECASTER)
PLANNERS = (ModelId.NOM_PLANNER, ModelId.COST_PLANNER, ModelId.SAFE_PLANNER)
RISK_PLANNERS = (ModelId.RISK_MEAN_PLANNER, ModelId.RISK_CVAR_PLANNER, ModelId.RISK_MAX_PLANNER)
"""The risk-aware baselines a K-mode run adds (K > 1), after :data:`PLANNERS` in report order."""
PLANS = ("demo", *(p.short for p in PLANNERS))
"""The rows of the plan x forecast matrix every run has: the demonstrated robot future and each planner's plan
(a K-mode run adds a row per risk-aware planner)."""
FORECASTS = ("gt", *(f.short for f in FORECASTERS))
"""Its columns: the observed human futures and each forecaster's forecasts."""
