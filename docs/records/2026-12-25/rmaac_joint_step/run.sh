# two runs side by side on the 2 cores, then again with the start order swapped
P=docs/records/2026-12-25/rmaac_joint_step/joint_ab.py
O=${OUT:-.}
python $P joint 3000 0 $O/p1_joint.json & python $P two-pass 3000 0 $O/p1_two_pass.json & wait
python $P two-pass 3000 0 $O/p2_two_pass.json & python $P joint 3000 0 $O/p2_joint.json & wait
