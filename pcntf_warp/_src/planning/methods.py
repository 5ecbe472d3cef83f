"""The navigation methods, declared once: which predictor, which field, which speed, which search.

========================  ==============================  =============  ===================  ========
method                    predictor                       field          field speed          search
========================  ==============================  =============  ===================  ========
``antf``                  kinematic unicycle              neural         ``s_geo``            rank
``mpc``                   generic WM                      neural         ``s_geo``            CEM
``pcntf``                 ELWM + physics decoders         neural         ``s_eff`` (decoded)  rank
``oracle``                Warp simulator, true regime     grid solver    ``s*`` (true)        rank
``pcntf-grid``            ELWM + physics decoders         grid solver    ``s_eff`` (decoded)  rank
``antf-grid``             kinematic unicycle              grid solver    ``s_geo``            rank
``pcntf-nocond``          ELWM + physics decoders         neural         ``s_geo``            rank
``pcntf-shuffledM``       ELWM, ``M`` shuffled            neural         ``s_eff`` (decoded)  rank
``pcntf-generic``         generic WM + its decoders       neural         ``s_eff`` (decoded)  rank
``pcntf-ft``              fine-tuned ELWM + decoders      neural (ft)    ``s_eff`` (decoded)  rank
``pcntf-noresolve``       ELWM + physics decoders         neural (**)    ``s_eff`` (decoded)  rank
``pcntf-truespeed``       ELWM + physics decoders         grid solver    ``s*`` (true)        rank
========================  ==============================  =============  ===================  ========

The ``oracle`` ranks with the terminal heading in its cost (``heading=1``, ``CostConfig.heading``); every other method
ranks by the terminal position alone (``NavConfig.heading`` sets one weight for all).

``pcntf-ft`` is PC-NTF with the models of ``pcntf train finetune`` (default folder ``runs/finetune``); its field is
the scene's fine-tuned one when fine-tuning covered the scene, else the scene's standard field (benchmark scenes
are never fine-tuning scenes). The methods on ``s_eff`` and a neural field re-solve the landmark field's landmarks
under every new ``s_eff`` before its fine-tuning (``NeuralTimeToGo(resolve_landmarks=True)``); (**)
``pcntf-noresolve`` only fine-tunes (the landmarks stay those of ``s_geo``), an ablation beyond the paper.

``pcntf-truespeed`` (beyond the paper, a diagnostic: the ceiling of ``pcntf-grid``'s speed decoder) is
``pcntf-grid`` with the decoded ``s_eff`` replaced by the episode's true ``s*``: the same ELWM rollouts and
consequence heads, so ``pcntf-grid`` against it measures what the speed decoder costs, and it against the ``oracle``
what ELWM's rollouts (and the oracle's heading term) cost.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MethodSpec:
    name: str
    predictor: str  # "kinematic" | "elwm" | "generic" | "elwm-ft" | "simulator"
    field: str  # "neural" | "grid"
    speed: str  # "geo" | "eff" | "true"
    search: str = "rank"  # "rank" | "cem"
    shuffle_M: bool = False
    resolve_landmarks: bool = True  # a neural field on s_eff: re-solve its landmarks under each new s_eff
    # CostConfig.heading of the method's ranking (the turn from the predicted terminal heading to the field's
    # direction there): 1 for the oracle, whose predicted heading is the one the robot will have; 0 for the learned
    # and kinematic predictors, which it cost success (README, "The terminal heading for the oracle")
    heading: float = 0.0

    @property
    def resolves_landmarks(self) -> bool:
        """Whether the method's field re-solves its landmarks: a neural field conditioned on ``s_eff``."""
        return self.resolve_landmarks and self.field == "neural" and self.speed == "eff"

    @property
    def world_model(self) -> str | None:
        return self.predictor if self.predictor in ("elwm", "generic", "elwm-ft") else None


METHODS = {m.name: m for m in (
    MethodSpec("antf", "kinematic", "neural", "geo"),
    MethodSpec("mpc", "generic", "neural", "geo", search="cem"),
    MethodSpec("pcntf", "elwm", "neural", "eff"),
    MethodSpec("oracle", "simulator", "grid", "true", heading=1.0),
    MethodSpec("pcntf-grid", "elwm", "grid", "eff"),
    MethodSpec("antf-grid", "kinematic", "grid", "geo"),
    MethodSpec("pcntf-nocond", "elwm", "neural", "geo"),
    MethodSpec("pcntf-shuffledM", "elwm", "neural", "eff", shuffle_M=True),
    MethodSpec("pcntf-generic", "generic", "neural", "eff"),
    MethodSpec("pcntf-ft", "elwm-ft", "neural", "eff"),
    MethodSpec("pcntf-noresolve", "elwm", "neural", "eff", resolve_landmarks=False),
    MethodSpec("pcntf-truespeed", "elwm", "grid", "true"),
)}

#: What ``pcntf eval nav`` runs without ``--methods``.
DEFAULT_METHODS = ("antf", "mpc", "pcntf", "oracle", "pcntf-grid")
#: The Table 4 ablations, in the paper's order (best first).
ABLATION_METHODS = ("pcntf", "pcntf-generic", "pcntf-shuffledM", "pcntf-nocond")
