"""The paper's model-free baselines on delayed environments (Table 1).

* ``memoryless``: :class:`MemorylessSAC`, SAC on the latest received observation.
* ``dcac``: :class:`DCAC`, delay-correcting actor-critic (Bouteiller et al., ICLR 2021).

Both are SAC agents (``agent.py``) with DrQ's pixel encoder and random shifts (``nets.py``),
trained by :class:`ModelFreeLoop` (``loop.py``); ``sac.py`` and ``dcac.py`` hold their pure math.
"""

from delayjax.baselines.agent import MemorylessSAC, SACConfig, SACState
from delayjax.baselines.dcac_agent import DCAC
from delayjax.baselines.loop import ModelFreeLoop

__all__ = ["DCAC", "MemorylessSAC", "ModelFreeLoop", "SACConfig", "SACState"]
