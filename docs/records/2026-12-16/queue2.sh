#!/usr/bin/env bash
cd /work/main
Q=/tmp/s8/q2
run() { name=$1; shift; echo "=== $name start $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $Q/log; "$@" > $Q/$name.txt 2>&1; echo "=== $name end $(date -u +%H:%M:%S) rc $?" >> $Q/log; }
run W2_m3ddpg python benchmarks/throughput.py --workload W2 --algo m3ddpg --alone-fraction 0 --out $Q/W2_m3ddpg.json
run W2_maddpg python benchmarks/throughput.py --workload W2 --algo maddpg --alone-fraction 0 --out $Q/W2_maddpg.json
run peer_W1 python benchmarks/peer_benchmarl.py --workloads W1 --repeats 3 --threads 1 --share-params --other-actions policy --out $Q/peer_W1.json
echo ALLDONE >> $Q/log
