# Objects Can Move: 3D change detection. `make demo` and `make test` do all set-up themselves.
SHELL := /bin/bash
VENV  ?= .venv
PY    := $(VENV)/bin/python
OCM   := $(VENV)/bin/ocm
SAMPLE ?= sample
OUT   ?= out/demo

.PHONY: install install-browser install-cutpursuit demo demo-cli test test-fast bench bench-speed bench-quick bench-full bench-dgcnn bench-real bench-real-quick bench-viewer viewer-screenshots serve clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@ldconfig -p | grep -q libusb-1.0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	@python3 -m venv --help >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq python3-venv; }
	@command -v redis-server >/dev/null || { apt-get update -qq && apt-get install -y -qq redis-server; }
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e ".[service,test]"
	touch $@

# the browser tests (docs pages, the viewer) drive Debian's Chromium with Playwright: no
# browser download, the page is rendered by SwiftShader
install-browser: install
	@test -x /usr/bin/chromium || { apt-get update -qq && apt-get install -y -qq chromium; }

# optional: the released code's cut-pursuit solver (builds from source, about 3 minutes;
# the 0.1.4 wheel does not import under numpy 2)
install-cutpursuit: install
	@$(PY) -c "import pycut_pursuit.cp_d1_lsx" 2>/dev/null || { \
	  $(PY) -m pip install -q --disable-pip-version-check setuptools wheel && \
	  $(PY) -m pip install -q --disable-pip-version-check --force-reinstall --no-build-isolation \
	    --no-binary pycut-pursuit --no-deps pycut-pursuit==0.1.3 && \
	  $(PY) -c "import pycut_pursuit.cp_d1_lsx"; } || \
	  echo "warning: pycut-pursuit did not build; optimization.method=cutpursuit stays unavailable"

$(SAMPLE)/poses.json: | install
	$(OCM) synth --out $(SAMPLE) --seed 0

# the main job on the bundled sample: first with the CLI, then through the service (HTTP, worker)
demo: install $(SAMPLE)/poses.json
	$(OCM) detect $(SAMPLE)/reference.ply $(SAMPLE)/rescan.ply --poses $(SAMPLE)/poses.json --out $(OUT)
	$(OCM) eval $(OUT) $(SAMPLE)/ground_truth
	$(PY) scripts/demo_service.py $(SAMPLE)

demo-cli: install $(SAMPLE)/poses.json
	$(OCM) detect $(SAMPLE)/reference.ply $(SAMPLE)/rescan.ply --poses $(SAMPLE)/poses.json --out $(OUT)

test: install install-browser install-cutpursuit
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

bench-speed: install
	$(PY) bench/speed.py

# the quality benchmark: every method on the seeded synthetic suite (+ semi-real cases
# when ../shared/data is present); full = 34 pairs, about 40 s a pair for all five methods here
bench-quick: install
	nice $(OCM) bench --suite quick --format markdown

bench-full: install
	@mkdir -p var/bench
	nice $(OCM) bench --suite full --format table --write bench/RESULTS.md --save-json var/bench/full.json \
	  --out var/bench/results

# the real-scan suite (pipeline/evaluation/realscan.py): cases built from ../shared/data into
# var/bench-cache; real-quick = 12 of its pairs. bench-real runs two shards in parallel (logs in
# var/bench/real-K.log), merges them and writes the real section of bench/RESULTS.md
bench-real-quick: install
	nice $(OCM) bench --suite real-quick --format table

bench-real: install
	@mkdir -p var/bench
	@nice $(OCM) bench --suite real --shard 0/2 --format table --save-json var/bench/real-0.json \
	  --out var/bench/results-real > var/bench/real-0.txt 2> var/bench/real-0.log & p0=$$!; \
	nice $(OCM) bench --suite real --shard 1/2 --format table --save-json var/bench/real-1.json \
	  --out var/bench/results-real > var/bench/real-1.txt 2> var/bench/real-1.log & p1=$$!; \
	wait $$p0 && wait $$p1 || { echo "bench-real: a shard failed (var/bench/real-*.log)"; exit 1; }
	$(OCM) bench --suite real --merge var/bench/real-0.json var/bench/real-1.json --format table \
	  --write bench/RESULTS.md --save-json var/bench/real.json

# the descriptor comparison: `ours` with DGCNN descriptors on the same pairs, merged
# with the FPFH run into bench/RESULTS.md (its "Descriptors" table); needs the weights
DGCNN_WEIGHTS ?= $(or $(OCM_DGCNN_WEIGHTS),../shared/models/dgcnn_semseg_s3dis_area6.t7)
bench-dgcnn: install
	@mkdir -p var/bench
	@test -f "$(DGCNN_WEIGHTS)" || { echo "bench-dgcnn: DGCNN weights not found at $(DGCNN_WEIGHTS) (set OCM_DGCNN_WEIGHTS)"; exit 2; }
	OCM_DGCNN_WEIGHTS="$(DGCNN_WEIGHTS)" nice $(OCM) bench --suite full --descriptor dgcnn --methods ours \
	  --format table --save-json var/bench/dgcnn.json --out var/bench/results-dgcnn
	$(OCM) bench --suite full --merge var/bench/full.json var/bench/dgcnn.json --format table --write bench/RESULTS.md

bench: bench-speed bench-full
	$(PY) bench/dgcnn_speed.py
	@if [ -f "$(DGCNN_WEIGHTS)" ]; then $(MAKE) bench-dgcnn; else echo "bench: DGCNN weights absent, descriptor comparison skipped"; fi

demo-service: install $(SAMPLE)/poses.json
	$(PY) scripts/demo_service.py $(SAMPLE)

test-service: install
	$(PY) -m pytest tests/service -m "not slow"

bench-service: install
	$(PY) scripts/bench_service.py --jobs 20 --concurrency 2

# the browser viewer: how soon it is interactive on a ~1M-point job (headless Chromium, SwiftShader)
bench-viewer: install install-browser
	$(PY) bench/viewer.py

# docs/img/viewer*.png: make demo's sample through the service, photographed in headless Chromium
viewer-screenshots: install install-browser $(SAMPLE)/poses.json
	$(PY) scripts/viewer_screenshots.py $(SAMPLE)

# Redis if none answers, one worker (+ beat), the API on $(OCM_HOST):$(OCM_PORT) (127.0.0.1:8000)
serve: install
	bash scripts/serve.sh

openapi: install
	$(PY) -m service.openapi > openapi/openapi.json

clean:
	rm -rf $(SAMPLE) out var .pytest_cache
