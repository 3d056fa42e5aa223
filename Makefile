# Two commands do all set-up on a fresh machine with only Python:
#   make demo   generate a ballet session and archive it with Prefect's embedded server
#   make test   lint and run the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
VALIDATOR := tools/gltf-validator/node_modules/.installed
THREE  := tools/three/dist/mocap-three.js
DEMO_DIR ?= out/demo

.PHONY: demo test lint bench clean three

$(STAMP): pyproject.toml
	@echo "==> creating $(VENV) and installing mocap-archive with its dependencies (first run: a few minutes)"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)
	@echo "==> installed into $(VENV)"

demo: $(STAMP) $(THREE)
	@echo "==> running the demo into $(DEMO_DIR): generate a session, start a local Prefect server, archive it"
	mkdir -p $(CURDIR)/out/prefect-home
	PREFECT_HOME=$(CURDIR)/out/prefect-home $(BIN)/mocap-archive demo --out $(DEMO_DIR)

lint: $(STAMP)
	$(BIN)/ruff check flows tasks schemas archive tests bench $(wildcard synthetic)

# The Khronos glTF validator (npm), pinned by tools/gltf-validator/package-lock.json.
$(VALIDATOR): tools/gltf-validator/package.json tools/gltf-validator/package-lock.json
	@echo "==> installing the Khronos glTF validator (npm) into tools/gltf-validator"
	npm ci --prefix tools/gltf-validator --no-audit --no-fund
	touch $(VALIDATOR)

# three.js for the archive browser (npm), pinned by tools/three/package-lock.json, bundled
# with esbuild into one classic script so that the pages also run from file://.
$(THREE): tools/three/package.json tools/three/package-lock.json tools/three/entry.js
	@echo "==> installing three.js (npm) into tools/three and bundling it for the archive browser"
	npm ci --prefix tools/three --no-audit --no-fund
	tools/three/node_modules/.bin/esbuild tools/three/entry.js --bundle --format=iife --minify --log-level=warning --outfile=$(THREE)

three: $(THREE)

test: $(STAMP) $(VALIDATOR) $(THREE) lint
	mkdir -p $(CURDIR)/out/prefect-test-home
	PREFECT_HOME=$(CURDIR)/out/prefect-test-home $(BIN)/python -m pytest -q

bench: $(STAMP)
	@echo "==> installing the benchmark extras"
	$(BIN)/python -m pip install --quiet -e '.[bench]'
	$(BIN)/python bench/bench_ingest.py
	$(BIN)/python bench/bench_scale.py --out bench/results_scale.md

clean:
	rm -rf $(VENV) out
