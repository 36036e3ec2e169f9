# The README's two commands: `make demo` (set up + the main job) and `make test` (set up + tests).
.PHONY: setup demo test lint bench clean

DEMO_TASK      ?= button-press-v3
DEMO_OUT       ?= outputs/demo/$(DEMO_TASK)
# proprio: the best VLM-free annotator on button-press (results/labels.md): gripper events + arm motion from
# the dataset's state, no images needed; changepoint: frame embeddings; oracle: simulator truth; vlm: a VLM server
DEMO_ANNOTATOR ?= proprio
# fast: decimated robot meshes, ~2-3x cheaper frames for conversion and the STDR PPO run (full: as simulated)
DEMO_RENDER    ?= fast
# the PPO budget shared by the three demo runs (STDR, Sparse, Human-Dense: same seed, same steps)
DEMO_PPO       ?= --total-steps 8192 --n-envs 4 --n-steps 256 --horizon 200 --eval-every 2048
PY := .venv/bin/python

setup:
	@scripts/setup.sh

# The reward-model pipeline for one task at small sizes (about 10 minutes on 2 CPU cores):
# convert -> annotate -> train reward -> evaluate it on held-out episodes -> short PPO run with it
# -> STDR, Sparse and Human-Dense PPO side by side (success and truth-stage curves + tables) and a Rerun
# recording of reward curves.
demo: setup
	.venv/bin/stdr-data convert metaworld --task $(DEMO_TASK) --episodes 10 --negatives 3 --render-profile $(DEMO_RENDER) --out $(DEMO_OUT)/data --overwrite --no-progress
	.venv/bin/stdr-data convert metaworld --task $(DEMO_TASK) --episodes 3 --negatives 2 --seed 1 --render-profile $(DEMO_RENDER) --out $(DEMO_OUT)/heldout --overwrite --no-progress
	.venv/bin/stdr-data annotate $(DEMO_OUT)/data --annotator $(DEMO_ANNOTATOR)
	.venv/bin/stdr-data info $(DEMO_OUT)/data
	$(PY) -m recipes.train_reward --dataset $(DEMO_OUT)/data --out $(DEMO_OUT)/reward --epochs 15 --overwrite
	$(PY) -m recipes.eval_reward --checkpoint $(DEMO_OUT)/reward --dataset $(DEMO_OUT)/heldout --out $(DEMO_OUT)/reward_eval
	$(PY) -m recipes.train_ppo --task $(DEMO_TASK) --reward stdr --reward-checkpoint $(DEMO_OUT)/reward $(DEMO_PPO) --out $(DEMO_OUT)/runs --overwrite --no-progress
	$(PY) -m recipes.train_ppo --task $(DEMO_TASK) --reward sparse $(DEMO_PPO) --out $(DEMO_OUT)/runs --overwrite --no-progress
	$(PY) -m recipes.train_ppo --task $(DEMO_TASK) --reward dense $(DEMO_PPO) --out $(DEMO_OUT)/runs --overwrite --no-progress
	$(PY) -m recipes.plot_curves $(DEMO_OUT)/runs
	$(PY) -m recipes.plot_curves $(DEMO_OUT)/runs --metric eval_truth_stage --out $(DEMO_OUT)/runs/truth_stage
	.venv/bin/stdr-viz rewards $(DEMO_OUT)/heldout --checkpoint $(DEMO_OUT)/reward --save $(DEMO_OUT)/reward_curves.rrd
	@echo "artefacts:"
	@echo "  datasets         $(DEMO_OUT)/data (train, annotated by $(DEMO_ANNOTATOR)), $(DEMO_OUT)/heldout"
	@echo "  reward model     $(DEMO_OUT)/reward (LeRobot layout: config.json + model.safetensors)"
	@echo "  reward eval      $(DEMO_OUT)/reward_eval"
	@echo "  PPO runs         $(DEMO_OUT)/runs/$(DEMO_TASK)/{stdr,sparse,dense}/seed0 (eval.csv, tb/, best.zip, last.zip)"
	@echo "  curves + tables  $(DEMO_OUT)/runs/curves.png, summary.md (success); runs/truth_stage/ (highest truth stage reached)"
	@echo "  Rerun recording  $(DEMO_OUT)/reward_curves.rrd (rerun $(DEMO_OUT)/reward_curves.rrd)"

test: setup
	.venv/bin/python -m pytest -q tests

lint: setup
	.venv/bin/ruff check .

bench: setup
	.venv/bin/python -m recipes.bench_convert

clean:
	rm -rf outputs .pytest_cache
