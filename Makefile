# Two commands: `make demo` and `make test`; each bootstraps .venv (pinned) by itself.
PYTHON ?= python3
VENV := .venv
BIN := $(CURDIR)/$(VENV)/bin
STAMP := $(VENV)/.installed
PKGS := anc_core anc_bringup anc_sim_node anc_controller_node anc_audio
# The ros-jazzy-* wheels look up package shares under AMENT_PREFIX_PATH.
export AMENT_PREFIX_PATH := $(CURDIR)/$(VENV)
export PATH := $(BIN):$(PATH)

.PHONY: demo compare test lint bench fuzz mutate fig4 fig5 fig6 colcon clean venv jack

venv: $(STAMP)

$(STAMP): requirements.txt $(foreach p,$(PKGS),$(p)/setup.py $(p)/package.xml)
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check -r requirements.txt
	# compat mode: plain path entries, so the regular packages win over the same-named
	# ament package folders when Python runs from the repository root.
	$(BIN)/pip install -q --disable-pip-version-check --no-deps --no-build-isolation \
		--config-settings editable_mode=compat $(foreach p,$(PKGS),-e $(p))
	@touch $@

# The ROS 2 graph in lockstep on the built-in room, 60 s of simulated time, DecNet-LMS
# (its model is trained on first use and cached); prints NR per mic.
demo: $(STAMP)
	rm -rf bags/demo
	$(BIN)/anc launch --algorithm decnet_lms --seconds 60 --mode lockstep --record bags/demo
	$(BIN)/anc bag info bags/demo
	$(BIN)/anc analyze bags/demo --out results/demo

# The offline comparison of every controller (the former demo).
compare: $(STAMP)
	$(BIN)/anc compare --paths room --noise white --seconds 60 --seed 0 --out results/compare

test: $(STAMP) lint jack
	$(BIN)/python -m pytest -q tests

# JACK (Debian's jackd2, with libjack-jackd2-dev and gcc for the ring client that the audio
# node and the cabin compile on first use) for the audio tests: installed when missing where
# this runs as root, else one line naming what to install.
JACK_OK := command -v jackd >/dev/null && command -v gcc >/dev/null && \
	test -f /usr/include/jack/jack.h
jack:
	@$(JACK_OK) || { [ "$$(id -u)" = 0 ] && apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq jackd2 libjack-jackd2-dev \
		gcc >/dev/null; } || { echo "make: JACK is missing: install Debian's jackd2, \
		libjack-jackd2-dev and gcc (apt-get install jackd2 libjack-jackd2-dev gcc)"; exit 1; }

# The fuzz campaign: every reader and decoder, 2000 generated cases per test (minutes).
fuzz: $(STAMP)
	ANC_FUZZ_EXAMPLES=2000 $(BIN)/python -m pytest -q tests/fuzz

# The mutation campaign (cosmic-ray, pinned in requirements-mutate.txt) over the kernels,
# runtimes, codec, session config, bag verifier, readers and identification: a seeded
# sample per module within 45 minutes on two cores; report in results/mutate/report.md.
mutate: $(STAMP)
	$(BIN)/pip install -q --disable-pip-version-check -r requirements-mutate.txt
	$(BIN)/python mutation/run.py --jobs 2 --minutes 45

lint: $(STAMP)
	$(BIN)/ruff check .

# Reports every figure against its target and exits 0; CHECK=1 exits 1 on an unmet target.
bench: $(STAMP)
	$(BIN)/python -m anc_core.bench $(if $(CHECK),--check)
	$(BIN)/python -m anc_audio.bench_jack $(if $(CHECK),--check)

fig4: $(STAMP)
	$(BIN)/anc experiment fig4 --out results/fig4

fig5: $(STAMP)
	$(BIN)/anc experiment fig5 --out results/fig5

# Car noise, primary path room -> room-moved at 35 s of 70 s (trains Deep MANC on first use).
fig6: $(STAMP)
	$(BIN)/anc experiment fig6 --out results/fig6

colcon: $(STAMP)
	cd ros_ws && $(BIN)/colcon build --symlink-install

clean:
	rm -rf $(VENV) ros_ws/build ros_ws/install ros_ws/log results
