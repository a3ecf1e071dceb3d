"""The five models' one vocabulary: every other name of a model is derived from its :class:`ModelId`.

=====================  ========  ==========  ==============  ==================
id (``results.json``)  short     trained by  stage folder    fed / feeds
=====================  ========  ==========  ==============  ==================
``mle_forecaster``     ``mle``   ``mle``     mle_forecaster  feeds nom and cost
``nom_planner``        ``nom``   ``nom``     nom_planner     fed mle_forecaster
``cost_planner``       ``cost``  ``game``    cost_planner    fed mle_forecaster
``adv_forecaster``     ``adv``   ``game``    game            feeds safe_planner
``safe_planner``       ``safe``  ``game``    game            fed adv_forecaster
=====================  ========  ==========  ==============  ==================

The Cost-Planner is the paper's Eq. 3 with its cost term and no adversary: the Safe-Planner's loss, init
(the Nom-Planner), epochs, optimiser and selection rule, against the frozen MLE forecasts. It is the control
that tells what the adversary adds beyond a cost term, so it reads the game's section (``trained by``) but
has its own stage.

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

__all__ = ["FORECASTERS", "FORECASTS", "MODELS", "ModelId", "PLANNERS", "PLANS"]


class ModelId(str, enum.Enum):
    """One of the five models; equal to (and formatted as) its id string."""

    MLE_FORECASTER = "mle_forecaster"
    ADV_FORECASTER = "adv_forecaster"
    NOM_PLANNER = "nom_planner"
    COST_PLANNER = "cost_planner"
    SAFE_PLANNER = "safe_planner"

    def __str__(self) -> str:
        return self.value

    @property
    def short(self) -> str:
        """``mle`` / ``adv`` / ``nom`` / ``cost`` / ``safe``: its label in the plan x forecast matrix and as a policy."""
        return self.value.split("_")[0]

    @property
    def is_planner(self) -> bool:
        return self.value.endswith("_planner")

    @property
    def forecaster(self) -> ModelId:
        """The forecaster a planner plans on (itself for a forecaster)."""
        return {ModelId.NOM_PLANNER: ModelId.MLE_FORECASTER, ModelId.COST_PLANNER: ModelId.MLE_FORECASTER,
                ModelId.SAFE_PLANNER: ModelId.ADV_FORECASTER}.get(self, self)

    @property
    def adversarial(self) -> bool:
        """Trained in the game (the Adv-Forecaster and the Safe-Planner)."""
        return self in (ModelId.ADV_FORECASTER, ModelId.SAFE_PLANNER)

    @property
    def section(self) -> str:
        """The config section of the stage that trains it: ``mle``, ``nom`` or ``game`` (the Cost-Planner's too)."""
        return "game" if self.adversarial or self is ModelId.COST_PLANNER else self.short

    @property
    def stage(self) -> str:
        """The folder of that stage in a seed's run folder: ``mle_forecaster``, ``nom_planner``, ``cost_planner`` or
        ``game``."""
        return "game" if self.adversarial else self.value

    @property
    def label(self) -> str:
        """The paper's name: ``MLE-Forecaster``, ``Safe-Planner``, ..."""
        short, role = self.value.split("_")
        return f"{short.upper() if short == 'mle' else short.capitalize()}-{role.capitalize()}"

    @classmethod
    def from_short(cls, short: str) -> ModelId:
        """The model whose :attr:`short` name is ``short``."""
        for model in cls:
            if model.short == short:
                return model
        raise ValueError(f"no model is called {short!r}; the short names are {[m.short for m in cls]}")


MODELS = tuple(ModelId)
"""The five, in report order."""
FORECASTERS = (ModelId.MLE_FORECASTER, ModelId.ADV_FORECASTER)
PLANNERS = (ModelId.NOM_PLANNER, ModelId.COST_PLANNER, ModelId.SAFE_PLANNER)
PLANS = ("demo", *(p.short for p in PLANNERS))
"""The rows of the plan x forecast matrix: the demonstrated robot future and each planner's plan."""
FORECASTS = ("gt", *(f.short for f in FORECASTERS))
"""Its columns: the observed human futures and each forecaster's forecasts."""
