#!/usr/bin/env bash
# Two queues side by side on the 2 cores (one torch thread each); Q=output folder.
Q=${Q:-.}; mkdir -p $Q
run() { name=$1; shift; echo "=== $name start $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $Q/log; "$@" > $Q/$name.txt 2>&1; echo "=== $name end $(date -u +%H:%M:%S) rc $?" >> $Q/log; }
q1() {
  run W3_rmaac python benchmarks/throughput.py --workload W3 --algo rmaac --alone-fraction 0 --out $Q/W3_rmaac.json
  run W2_m3ddpg python benchmarks/throughput.py --workload W2 --algo m3ddpg --alone-fraction 0 --out $Q/W2_m3ddpg.json
}
q2() {
  run W3_maddpg python benchmarks/throughput.py --workload W3 --algo maddpg --alone-fraction 0 --out $Q/W3_maddpg.json
  run W2_maddpg python benchmarks/throughput.py --workload W2 --algo maddpg --alone-fraction 0 --out $Q/W2_maddpg.json
  run W2_rmaac python benchmarks/throughput.py --workload W2 --algo rmaac --alone-fraction 0 --out $Q/W2_rmaac.json
}
q1 & q2 & wait
echo ALLDONE >> $Q/log
