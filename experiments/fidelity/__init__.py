"""World-model fidelity under random delays: every world-model variant trained on the same fixed
delayed data and judged on held-out data by what it predicts about the present
(``python -m experiments.fidelity``; :mod:`.data`, :mod:`.variants`, :mod:`.bench`,
:mod:`.report`, :mod:`.run`)."""
