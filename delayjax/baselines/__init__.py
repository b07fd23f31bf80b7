"""The paper's model-free baselines on delayed environments (Table 1).

* ``memoryless``: :class:`MemorylessSAC`, SAC on the latest received observation.
* ``dcac``: :class:`DCAC`, delay-correcting actor-critic (Bouteiller et al., ICLR 2021).
* ``dtrpo``: :class:`DTRPO`, TRPO on a learned belief (Liotet et al., IJCNN 2021), trained
  on-policy by :class:`OnPolicyLoop`.

Both are SAC agents (``agent.py``) with DrQ's pixel encoder and random shifts (``nets.py``),
trained by :class:`ModelFreeLoop` (``loop.py``); ``sac.py`` and ``dcac.py`` hold their pure math.
"""

from delayjax.baselines.agent import MemorylessSAC, SACConfig, SACState
from delayjax.baselines.dcac_agent import DCAC
from delayjax.baselines.dtrpo import DTRPO, TRPOConfig, TRPOState
from delayjax.baselines.loop import ModelFreeLoop, OnPolicyLoop

__all__ = [
    "DCAC",
    "DTRPO",
    "MemorylessSAC",
    "ModelFreeLoop",
    "OnPolicyLoop",
    "SACConfig",
    "SACState",
    "TRPOConfig",
    "TRPOState",
]
