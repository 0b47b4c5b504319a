# Two entry points that set themselves up on a fresh machine:
#   make simulate   - create .venv, install fedvru, run a 5-vehicle fleet for 10 rounds
#   make test       - create .venv, install fedvru with its test extras, run the tests
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
SIM_OUT ?= runs/simulate-$(shell date +%Y%m%d-%H%M%S)

.PHONY: venv simulate test benchmarks clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[dev,nuscenes,onnxruntime]"
	$(BIN)/pip install --quiet --no-deps nuscenes-devkit==1.2.0
	touch $@

venv: $(BIN)/.installed

simulate: venv
	$(BIN)/fedvru simulate --clients 5 --rounds 10 --max-slowdown 3 --dropout 0.1 --round-timeout-s 10 --out $(SIM_OUT)

test: venv
	$(BIN)/pytest -q

benchmarks: venv
	$(BIN)/python benchmarks/round_overhead.py --out benchmarks/results

clean:
	rm -rf $(VENV) runs
