# Two entry points: `make demo` and `make test`. Each creates .venv when missing.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

LTS_VENV := .venv-blender-lts
LTS_STAMP := $(LTS_VENV)/.installed

.PHONY: demo test test-blender-lts lint venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch first: a bare "torch" would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[blender,dev,eval]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/fite demo

test: $(STAMP)
	$(VENV)/bin/ruff check fite_core fite_blender tests tools
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q

# The Blender tests again on the Blender 4.2 LTS module (bpy 4.2), in a venv of its own.
$(LTS_STAMP): pyproject.toml
	test -x $(LTS_VENV)/bin/python || $(PYTHON) -m venv $(LTS_VENV)
	$(LTS_VENV)/bin/python -m pip install -q --upgrade pip
	$(LTS_VENV)/bin/python -m pip install -q torch==2.13.0
	$(LTS_VENV)/bin/python -m pip install -q -e ".[blender-lts,dev,eval]"
	touch $(LTS_STAMP)

test-blender-lts: $(LTS_STAMP)
	$(LTS_VENV)/bin/python -m pytest -q -m bpy tests/blender

lint: $(STAMP)
	$(VENV)/bin/ruff check fite_core fite_blender tests tools
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) $(LTS_VENV) demo_out
