"""The paper's model-free baselines on delayed environments (Table 1).

* ``memoryless``: :class:`MemorylessSAC`, SAC on the latest received observation.
* ``dcac``: :class:`DCAC`, delay-correcting actor-critic (Bouteiller et al., ICLR 2021).
* ``dtrpo``: :class:`DTRPO`, TRPO on a learned belief (Liotet et al., IJCNN 2021), trained
  on-policy (:class:`OnPolicyRollout`).

The first two are SAC agents (``agent.py``) with DrQ's pixel encoder and random shifts
(``nets.py``), trained off-policy on their own view of each step (:class:`AgentView`);
``sac.py`` and ``dcac.py`` hold their pure math. All three are trained by
:class:`delayjax.training.Loop` with the strategy of ``collect.py``; nothing here imports
:mod:`delayjax.dreamer`.
"""

from delayjax.baselines.agent import MemorylessSAC, SACConfig, SACState
from delayjax.baselines.collect import AgentView, OnPolicyRollout
from delayjax.baselines.dcac_agent import DCAC
from delayjax.baselines.dtrpo import DTRPO, TRPOConfig, TRPOState

__all__ = [
    "DCAC",
    "DTRPO",
    "AgentView",
    "MemorylessSAC",
    "OnPolicyRollout",
    "SACConfig",
    "SACState",
    "TRPOConfig",
    "TRPOState",
]
