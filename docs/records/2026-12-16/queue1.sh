#!/usr/bin/env bash
cd /work/main
Q=/tmp/s8/q; mkdir -p $Q
run() { name=$1; shift; echo "=== $name start $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> $Q/log; "$@" > $Q/$name.txt 2>&1; echo "=== $name end $(date -u +%H:%M:%S) rc $?" >> $Q/log; }
for W in W1 W2; do run rcA_$W python benchmarks/throughput.py --workload $W --round-costs --blocks 20 --rounds-per-block 5 --out $Q/rcA_$W.json; done
run rcA_W3 python benchmarks/throughput.py --workload W3 --round-costs --blocks 15 --rounds-per-block 2 --out $Q/rcA_W3.json
run W3_maddpg python benchmarks/throughput.py --workload W3 --algo maddpg --alone-fraction 0 --out $Q/W3_maddpg.json
run W3_rmaac python benchmarks/throughput.py --workload W3 --algo rmaac --alone-fraction 0 --out $Q/W3_rmaac.json
run W2_maddpg python benchmarks/throughput.py --workload W2 --algo maddpg --alone-fraction 0 --out $Q/W2_maddpg.json
run W2_rmaac python benchmarks/throughput.py --workload W2 --algo rmaac --alone-fraction 0 --out $Q/W2_rmaac.json
for W in W1 W2; do run rcB_$W python benchmarks/throughput.py --workload $W --round-costs --blocks 20 --rounds-per-block 5 --out $Q/rcB_$W.json; done
run rcB_W3 python benchmarks/throughput.py --workload W3 --round-costs --blocks 15 --rounds-per-block 2 --out $Q/rcB_W3.json
run bit_before env PYTHONPATH=/tmp/s8/cc python benchmarks/bit_identity.py --out $Q/before.pt
run bit_after python benchmarks/bit_identity.py --out $Q/after.pt
run bit_cmp python benchmarks/bit_identity.py --compare $Q/before.pt $Q/after.pt
echo ALLDONE >> $Q/log
