# Quick start: `make demo` and `make test`. Both create .venv at the repo root on first use.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export WANDB_MODE ?= offline
export MUJOCO_GL ?= egl

.PHONY: setup test lint format demo bench docs wheel-check clean

setup: $(STAMP)

# Without CUDA, install the CPU torch build that lies on disk first, so no multi-GB CUDA build is pulled;
# with CUDA (nvidia-smi answers), a plain install takes torch from the index as usual.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then \
	  echo "CUDA found: torch from the index"; \
	else \
	  $(PY) -m pip install -q torch==2.13.0; \
	fi
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

demo: $(STAMP)
	$(PY) recipes/demo.py

# The documentation site (docs/, sphinx): warnings are errors, every cross-reference must resolve (-n); -E
# rebuilds from scratch so that no warning hides in an unchanged page. Output: docs/_build/html/index.html.
# The docs extra of pyproject.toml is installed once, as its requirements alone (no reinstall of the package).
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): pyproject.toml $(STAMP)
	$(PY) -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['docs']))" > $(VENV)/docs-requirements.txt
	$(PY) -m pip install -q -r $(VENV)/docs-requirements.txt
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(PY) -m sphinx -b html -W --keep-going -n -E -q docs docs/_build/html

# Build the wheel from a clean copy of the checkout, check its contents, install it outside the repository and
# run the README's example with it (.ci/check_wheel.py).
wheel-check: $(STAMP)
	$(PY) .ci/check_wheel.py

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache docs/_build docs/auto_tutorials
