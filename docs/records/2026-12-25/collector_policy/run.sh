cd /tmp
P=/work/main/docs/records/2026-12-25/collector_policy/policy_ab.py
V=/work/venv/bin/python
$V $P direct maddpg 4000 0 /work/perf/cp/p1_direct.json & $V $P sequential maddpg 4000 0 /work/perf/cp/p1_seq.json & wait
$V $P sequential maddpg 4000 0 /work/perf/cp/p2_seq.json & $V $P direct maddpg 4000 0 /work/perf/cp/p2_direct.json & wait
echo done
