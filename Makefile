# One-command set-up: every target below creates .venv and builds the colcon workspace first,
# and both steps are no-ops when nothing they depend on changed.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
VENV_STAMP := $(VENV)/.installed
BUILD_STAMP := ros2_ws/install/.built
KERNEL_STAMP := ros2_ws/install/.kernels
# the numba kernels' sources (sls_uq_monitor.kernel_cache.KERNEL_SOURCES, checked by a test):
# a change to one of them gives the kernels a fresh cache, compiled here again
KERNEL_SOURCES := $(addprefix sls_uq_monitor/sls_uq_monitor/,core/cf_kernels.py pixel_kernels.py \
	batch_kernels.py core/clip.py twin_kernels.py kernel_cache.py)
PKG_FILES := $(shell find sls_graph sls_thermal_plant sls_pid_controller sls_uq_monitor \
	\( -name package.xml -o -name setup.py -o -name setup.cfg -o -path '*/resource/*' \
	   -o -path '*/config/*' -o -path '*/launch/*' \) -type f 2>/dev/null)
ENV := source env.sh &&
PYTEST_ARGS ?=
# Test files run on two pytest-xdist workers, a file's tests on one worker (its module fixtures -
# recorded graph runs - are made once). PYTEST_WORKERS=0 runs them in this process.
PYTEST_WORKERS ?= 2

.PHONY: setup test demo bench clean lint

setup: $(BUILD_STAMP) $(KERNEL_STAMP)

$(VENV_STAMP): requirements.txt constraints.txt
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
	@touch $@

# --symlink-install: edits to the Python sources take effect without a rebuild.
$(BUILD_STAMP): $(VENV_STAMP) $(PKG_FILES)
	@cd ros2_ws && ../$(VENV)/bin/colcon build --symlink-install > log-build.txt 2>&1 \
	    || { cat log-build.txt; exit 1; }
	@echo "colcon build: ok (ros2_ws/log-build.txt)"
	@touch $@

# compile the numba kernels into their cache now, not inside a live graph's first ticks
$(KERNEL_STAMP): $(BUILD_STAMP) $(KERNEL_SOURCES)
	@$(ENV) python -m sls_uq_monitor.warm_kernels
	@touch $@

test: setup lint
	$(ENV) python -m pytest -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

lint: setup
	$(ENV) ruff check .

demo: setup
	$(ENV) sls-uq demo

bench: setup
	$(ENV) sls-uq bench

clean:
	rm -rf ros2_ws/build ros2_ws/install ros2_ws/log
