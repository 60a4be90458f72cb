# Set-up is idempotent: a fresh clone gets a virtual environment with torch 2.13.0 (CPU) first,
# then the package and its extras. Everything else runs from that environment.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL ?= egl
RUN ?= demo

.PHONY: setup avr-toolchain test demo bench lint firmware firmware-sim clean

# The firmware tests (sketch builds, simavr runs) need Debian's AVR toolchain: installed with apt-get when it
# is missing and apt-get is there (as root, or through sudo without a password); otherwise they skip.
AVR_PACKAGES := gcc-avr binutils-avr avr-libc arduino-core-avr arduino-mk simavr libsimavr-dev

setup: $(VENV)/.installed avr-toolchain

avr-toolchain:
	@if command -v avr-gcc >/dev/null && command -v simavr >/dev/null && test -f /usr/share/arduino/Arduino.mk \
	    && test -f /usr/include/simavr/sim_avr.h; then :; \
	elif command -v apt-get >/dev/null; then \
	  if [ "$$(id -u)" = 0 ]; then sudo=; elif command -v sudo >/dev/null; then sudo="sudo -n"; else sudo=none; fi; \
	  if [ "$$sudo" = none ]; then echo "setup: not root and no sudo: the firmware tests will skip"; \
	  else echo "setup: installing the AVR toolchain ($(AVR_PACKAGES))"; \
	    ($$sudo apt-get update -qq && $$sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      --no-install-recommends $(AVR_PACKAGES) >/dev/null) \
	    || echo "setup: the AVR toolchain was not installed: the firmware tests will skip"; fi; \
	else echo "setup: no apt-get: install $(AVR_PACKAGES) for the firmware tests (they skip without)"; fi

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
