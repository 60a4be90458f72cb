# Set-up is idempotent: a fresh clone gets a virtual environment with torch 2.13.0 (CPU) first,
# then the package and its extras. Everything else runs from that environment.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL ?= egl
RUN ?= demo

.PHONY: setup test demo bench lint firmware firmware-sim clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install "torch==2.13.0"
	$(PIP) install -e ".[dev,video,distributed]"
	touch $@

test: setup
	$(PY) -m pytest -m "not slow" -q

demo: setup
	$(PY) recipes/demo.py --run $(RUN)

bench: setup
	$(PY) -m pytest -m slow -q
	for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# Builds the Arduino Mega sketch (needs Debian's gcc-avr avr-libc arduino-core-avr arduino-mk).
firmware:
	$(MAKE) -C firmware/meped_servo_bridge

# The DNN-CPG's C export on the ATmega2560 in simavr (needs gcc-avr avr-libc simavr): one JSON line with
# cycles_per_step, ms_per_step, sram_bytes, flash_bytes.
firmware-sim: setup
	$(PY) benchmarks/firmware_sim.py

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf outputs .pytest_cache
