cd /work/main
PY="env PYTHONPATH=/work/main /tmp/clone_s45/.venv/bin/python"
D=/tmp/pilot46g/long_horizon_eval
$PY -m experiments.evaluate --agent stop --data $D --split long_horizon --episodes 48 --batch 48 --policy auto --out /tmp/pilot46g/floor --videos 0 --maps 0 --no-progress > /tmp/pilot46g/floor.log 2>&1
for r in ps pa2; do
$PY -m experiments.evaluate --checkpoint /tmp/pilot45/$r/work/long_horizon.baseline.tf --data $D --split long_horizon --episodes 48 --batch 48 --policy auto --out /tmp/pilot46g/$r --videos 0 --maps 0 --no-progress > /tmp/pilot46g/$r.log 2>&1
done
echo done > /tmp/pilot46g/DONE
