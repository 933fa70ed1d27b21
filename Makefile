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

demo: $(STAMP)
	$(BIN)/vla-steer tasks
	$(BIN)/vla-steer collect --task open_drawer --style quickly --episodes 10 --seed 0 --out out/demo/open_drawer_quickly.hdf5
	$(BIN)/vla-steer collect --task close_drawer --style slowly --episodes 10 --seed 0 --out out/demo/close_drawer_slowly.hdf5
	$(BIN)/vla-steer render-demo out/demo/open_drawer_quickly.hdf5 --demo 0 --out out/demo/open_drawer_quickly.gif
	$(BIN)/vla-steer render-demo out/demo/close_drawer_slowly.hdf5 --demo 0 --out out/demo/close_drawer_slowly.gif
	@echo "demo artifacts in out/demo/"

test: $(STAMP)
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) out
