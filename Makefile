# Two commands do everything on a fresh machine with Python >= 3.10:
#   make demo   -- set up .venv (first time), run the SLAM pipeline on the built-in sample, print where results are
#   make test   -- set up .venv (first time), run the test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup syslibs clean

setup: $(STAMP)

# open3d's wheel links against the system library libusb-1.0.
syslibs:
	@if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)) || exit 1; \
	  else \
	    echo "open3d needs the system library libusb-1.0; run: sudo apt-get install -y libusb-1.0-0  (then re-run make)"; \
	    exit 1; \
	  fi; \
	fi
	@# Optional: SuiteSparse + OpenBLAS let the back-end use CHOLMOD (scikit-sparse); without them it uses SuperLU.
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	    ! dpkg -s libsuitesparse-dev libopenblas0-serial >/dev/null 2>&1; then \
	  echo "installing libsuitesparse-dev libopenblas0-serial (optional: faster back-end solver)"; \
	  apt-get install -y -qq libsuitesparse-dev libopenblas0-serial >/dev/null 2>&1 || \
	  (apt-get update -qq >/dev/null && apt-get install -y -qq libsuitesparse-dev libopenblas0-serial >/dev/null 2>&1) || \
	  echo "SuiteSparse not installed: the back-end falls back to SuperLU"; \
	fi

$(STAMP): pyproject.toml | syslibs
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@# scikit-sparse 0.5 needs SuiteSparse >= 7; Debian 12 has 5.12, which 0.4.x builds against.
	@if [ -f /usr/include/suitesparse/cholmod.h ]; then \
	  $(BIN)/python -m pip install -q 'scikit-sparse>=0.4.12,<0.5' 2>/dev/null || \
	  $(BIN)/python -m pip install -q scikit-sparse 2>/dev/null || \
	  echo "scikit-sparse did not build: the back-end uses SuperLU (slower)"; \
	fi
	@touch $(STAMP)

# The sample is committed; regenerate it (deterministic, about 30 s) if it was deleted.
SAMPLE := sequences/sample/poses/00.txt
$(SAMPLE): | $(STAMP)
	$(BIN)/python scripts/make_sample.py -o sequences/sample

demo: syslibs $(STAMP) $(SAMPLE)
	$(BIN)/vslam run sequences/sample -o results/sample --overwrite

test: syslibs $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) results
