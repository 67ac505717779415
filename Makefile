# pnetsim: `make run` runs the default scene on 2 ranks, `make test` runs every test.
# Both set the machine up on first use (scripts/bootstrap.sh, then a stamp file).

VENV    ?= .venv
PY      := $(VENV)/bin/python
NP      ?= 2
# The default scene: the 2D sand column, implicit with PlasticityNet models/sand2d.pt, dt = 1e-3.
SCENE   ?= runs/sand2d_implicit.toml
OUT     ?= out/$(basename $(notdir $(SCENE)))
STAMP   := .stamps/bootstrap
# Open MPI refuses root without these; one thread per rank for BLAS/torch/numba.
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
export OMP_NUM_THREADS := 1
export NUMBA_NUM_THREADS := 1
MPIEXEC ?= mpiexec --oversubscribe

.PHONY: setup run test test-serial test-mpi lint bench clean

$(STAMP): scripts/bootstrap.sh pyproject.toml
	bash scripts/bootstrap.sh
	@mkdir -p $(dir $@) && touch $@

setup: $(STAMP)

run: $(STAMP)
	$(MPIEXEC) -n $(NP) $(VENV)/bin/pnetsim run $(SCENE) --out $(OUT) --force
	$(VENV)/bin/pnetsim render $(OUT) --frames last

lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .
	bash scripts/check_self_contained.sh

test-serial: $(STAMP)
	$(PY) -m pytest -m "not mpi"

# A rank that fails outside a collective assertion would leave the other waiting: cap the time.
test-mpi: $(STAMP)
	timeout 900 $(MPIEXEC) -n 2 $(PY) -m pytest -p no:cacheprovider -m mpi
	timeout 300 $(MPIEXEC) -n 4 $(PY) -m pytest -p no:cacheprovider -m mpi -q tests/test_migration.py tests/test_partition.py

test: lint test-serial test-mpi

# The Taichi reference lives in its own venv so the project's stays clean.
.venv-taichi/bin/python:
	python3 -m venv .venv-taichi
	.venv-taichi/bin/pip install -q taichi==1.7.4 numpy

bench: $(STAMP) .venv-taichi/bin/python
	$(VENV)/bin/pnetsim bench explicit --reference .venv-taichi/bin/python

clean:
	rm -rf out .pytest_cache

# Retrain every shipped PlasticityNet model (docs/models.md; minutes each on one CPU thread).
TRAIN := $(PY) train/plasticitynet.py --quiet
.PHONY: models
models: $(STAMP)
	$(TRAIN) --scene runs/sand2d.toml --material sand --out models/sand2d.pt --hidden 16
	$(TRAIN) --scene runs/sand2d.toml --material sand --out models/sand2d_tangent.pt --tangent 1.0
	$(TRAIN) --scene runs/snow2d.toml --material snow --out models/snow2d.pt --hidden 16
	$(TRAIN) --scene runs/metal2d_stiff.toml --material metal --out models/metal2d.pt \
		--hidden 64 --epochs 200 --patience 30
	$(TRAIN) --scene runs/metal2d_stiff.toml --material metal --out models/metal2d_32.pt
	$(TRAIN) --scene runs/metal2d.toml --material metal --out models/metal2d_e7.pt
	$(TRAIN) --scene runs/sand3d.toml --material sand --out models/sand3d.pt
	$(TRAIN) --scene runs/snow3d.toml --material snow --out models/snow3d.pt
	$(TRAIN) --scene runs/metal3d.toml --material metal --out models/metal3d.pt
	$(PY) train/return_mapping.py --scene runs/metal2d_stiff.toml --material metal --out models/metal2d_nh_return.pt
	$(PY) train/return_mapping.py --scene runs/metal3d.toml --material metal --out models/metal3d_nh_return.pt
	$(TRAIN) --scene runs/metal2d_stiff.toml --material metal --set elasticity='"neo_hookean"' \
		--return-mapping models/metal2d_nh_return.pt --out models/metal2d_nh.pt \
		--hidden 64 --epochs 200 --patience 30
	$(TRAIN) --scene runs/sand2d.toml --material sand --out models/sand2d_box001.pt --box 0.01
	$(PY) train/accuracy.py models/sand2d.pt models/sand2d_tangent.pt models/sand2d_box001.pt \
		models/snow2d.pt models/metal2d.pt models/metal2d_32.pt models/metal2d_e7.pt models/sand3d.pt models/snow3d.pt \
		models/metal3d.pt
	$(PY) train/accuracy.py --return-mapping models/metal2d_nh_return.pt models/metal2d_nh.pt
