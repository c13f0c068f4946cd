# One-command entry points. Each creates (or reuses) .venv and installs the project into it.
# torch is installed first as TORCH_PIN (torch==2.13.0; a torch already in .venv that satisfies it
# is kept); set TORCH_PIN= (empty) to let pip choose. The install runs once per pyproject.toml:
# `make clean` before changing TORCH_PIN.
PYTHON ?= python3
VENV ?= .venv
TORCH_PIN ?= torch==2.13.0
BIN := $(VENV)/bin

.PHONY: install demo test benchmark clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	if [ -n "$(TORCH_PIN)" ]; then $(BIN)/python -m pip install -q "$(TORCH_PIN)"; fi
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

install: $(BIN)/.installed

demo: install
	$(BIN)/python experiments/compare_models.py --quick $(ARGS)

benchmark: install
	$(BIN)/python experiments/compare_models.py $(ARGS)

test: install
	$(BIN)/python -m pytest -q $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info
