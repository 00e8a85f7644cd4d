"""Drawing missions: the paper's fig. 3 frames and GIFs replayed from a ledger or results
(mission.py), each robot's chosen-plan terms (terms.py), and the colours and markers both use
(style.py)."""
