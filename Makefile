# vln_jax: the two commands a fresh machine needs are `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
OUT     ?= outputs/demo
# tests/conftest.py turns on a persistent compilation cache in .jax_cache (0.5 s minimum):
# a warm cache makes a second `make test` much faster; a cold one costs about nothing.
# Runners use one only if JAX_COMPILATION_CACHE_DIR is set (the GPU prelude tools/gpu_env.sh does).
export JAX_DEFAULT_MATMUL_PRECISION ?= highest
export MUJOCO_GL ?= disable
export PYTHONUNBUFFERED := 1

.PHONY: setup test demo bench lint scene locomotion navigator dataset evaluate clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[test]'
	rm -f $(VENV)/.installed-*
	touch $@

# pytest exit code 5 ("no tests collected") is a failure here, never a silent pass.
test: setup
	$(VPY) -m pytest -n 2 --dist loadfile --no-loadscope-reorder tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

demo: setup
	$(VPY) -m experiments.demo --out $(OUT)

bench: setup
	$(VPY) -m experiments.benchmark world

lint: setup
	$(VPY) -m ruff check vln_jax experiments tests bench

# brax PPO for the Go2 joystick policy (GPU): the shipped policy's run (session 41: 81.1M steps in
# 590 s on one H100). Writes LOCO_OUT, not the shipped data/policies/go2_joystick. The shipped one
# was then picked and shipped with `python -m bench.turn_probe LOCO_OUT/snapshots/*.npz --seconds 6
# --envs 64` (prints "best: SNAPSHOT") and `python tools/ship_policy.py LOCO_OUT STAGES.json
# --weights SNAPSHOT` (STAGES.json: data/policies/go2_joystick/training_stages.json's layout).
LOCO_OUT  ?= data/policies/go2_joystick_run
LOCO_ARGS ?=
locomotion: setup
	$(VPY) -m experiments.train_locomotion --out $(LOCO_OUT) --preset paper --ppo.num_timesteps 80000000 \
	  --ppo.num_evals 10 --ppo.policy_symmetry sagittal --env.command.nav_weights 1,1,1 $(LOCO_ARGS)

# teacher-forced navigator training, small preset, on VLN-Go2-Matterport episode folders:
#   make navigator DATA=path/to/episodes [NAV_OUT=runs/navigator_small] [NAV_ARGS="--iterations 200"]
NAV_OUT  ?= runs/navigator_small
NAV_ARGS ?=
navigator: setup
	@test -n "$(DATA)" || { echo "make navigator: set DATA=<folder of episode folders>"; exit 2; }
	$(VPY) -m experiments.train_navigator --data $(DATA) --out $(NAV_OUT) --preset small $(NAV_ARGS)

# expert dataset (needs the trained policy from `make locomotion`):
#   make dataset [EPISODES=1000] [TASK=r2r|long_horizon] [DATASET_OUT=data/datasets/$(TASK)] [DATASET_ARGS="--batch 256"]
# (r2r also exports VLN-Go2-Matterport folders, long_horizon VLN-CE json; both write stats.json/png)
EPISODES    ?= 1000
TASK        ?= r2r
DATASET_OUT ?= data/datasets/$(TASK)
DATASET_ARGS ?=
dataset: setup
	$(VPY) -m experiments.generate_dataset --episodes $(EPISODES) --out $(DATASET_OUT) --task $(TASK) \
		--export $(if $(filter r2r,$(TASK)),go2_matterport,vlnce) $(DATASET_ARGS)

# closed-loop evaluation of a checkpoint (or a baseline) on a native dataset of evaluation episodes:
#   make evaluate EVAL_DATA=data/datasets/eval_unseen CKPT=runs/navigator_small [SPLIT=unseen] [EVAL_ARGS="--episodes 1000"]
#   make evaluate EVAL_DATA=... AGENT=oracle        (random | forward | oracle: no checkpoint)
SPLIT     ?= unseen
AGENT     ?=
EVAL_ARGS ?=
evaluate: setup
	@test -n "$(EVAL_DATA)" || { echo "make evaluate: set EVAL_DATA=<native dataset folder>"; exit 2; }
	@test -n "$(CKPT)$(AGENT)" || { echo "make evaluate: set CKPT=<checkpoint or run folder> or AGENT=random|forward|oracle"; exit 2; }
	$(VPY) -m experiments.evaluate $(if $(CKPT),--checkpoint $(CKPT),--agent $(AGENT)) --data $(EVAL_DATA) \
		--split $(SPLIT) $(EVAL_ARGS)

scene: setup
	$(VPY) -m experiments.scene --seed 3 --out out/scene_3 --frames 4

clean:
	rm -rf out .pytest_cache .ruff_cache
