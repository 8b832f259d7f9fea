# two runs side by side on the 2 cores, then again with the start order swapped
P=docs/records/2026-12-25/m3ddpg_closed_form/closed_form_ab.py
O=${OUT:-.}
python $P closed 3000 0 $O/p1_closed.json & python $P generic 3000 0 $O/p1_generic.json & wait
python $P generic 3000 0 $O/p2_generic.json & python $P closed 3000 0 $O/p2_closed.json & wait
