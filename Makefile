# vla-steer: `make demo` and `make test` create .venv on first use (Python 3.11).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test install system-deps clean

install: $(STAMP)

# torch first, pinned: 2.13.0 is a local CPU wheel; an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml | system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray,libero]'
	touch $(STAMP)

# Headless MuJoCo rendering needs EGL through Mesa (osmesa as the fallback); the report test
# opens the HTML report in Debian's Chromium.
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL_mesa.so.0' || ! ldconfig -p | grep -q 'libOSMesa.so' \
			|| ! command -v chromium >/dev/null; then \
		echo "installing system packages: Mesa EGL/OSMesa (headless rendering), chromium (report test)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
			libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 chromium >/dev/null; \
	fi

# The whole method on the shipped tiny VLA (about 4 minutes on 2 cores; add --quick for ~2).
demo: $(STAMP)
	$(BIN)/vla-steer demo --out runs/demo
	@echo "open runs/demo/index.html"

test: $(STAMP)
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) out
