# hiflpc_ros: two-command set-up.
#   make demo   - set up (first time only) and run the demo
#   make test   - set up (first time only) and run the test suite
# `make setup` is idempotent: stamp files make a second run a no-op, and the
# colcon install space is rebuilt only when the package's sources change.
#
# ROS 2 distribution: Jazzy (LTS) by default; `make setup ROS_DISTRO=kilted` (and
# `make test ROS_DISTRO=kilted`, ...) sets up and uses Kilted instead. Each distribution
# has a venv, a build and an install space of its own, side by side:
#   jazzy:  .venv         build/         install/
#   kilted: .venv-kilted  build-kilted/  install-kilted/
# so both can be set up at once (the cross-distribution graph test uses both).

SHELL := /bin/bash

ROS_DISTROS := jazzy kilted
ROS_DISTRO  ?= jazzy
ifeq ($(filter $(ROS_DISTRO),$(ROS_DISTROS)),)
  ifeq ($(origin ROS_DISTRO),environment)
    $(warning ROS_DISTRO=$(ROS_DISTRO) from the environment (a sourced ROS install?) is not one hiflpc_ros sets up ($(ROS_DISTROS)): using jazzy)
    override ROS_DISTRO := jazzy
  else
    $(error ROS_DISTRO=$(ROS_DISTRO): hiflpc_ros sets up one of: $(ROS_DISTROS))
  endif
endif
SUFFIX := $(if $(filter jazzy,$(ROS_DISTRO)),,-$(ROS_DISTRO))

# Interpreter used to create the venv (the ROS 2 wheels are cp311).
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   ?= .venv$(SUFFIX)
VPY    := $(VENV)/bin/python
VPIP   := $(VPY) -m pip
COLCON := $(VENV)/bin/colcon

REQUIREMENTS := requirements.txt requirements-$(ROS_DISTRO).txt
CONSTRAINTS  := constraints-$(ROS_DISTRO).txt

PKG          := hiflpc_ros
BUILD_BASE   := build$(SUFFIX)
INSTALL_BASE := install$(SUFFIX)
LOG_BASE     := log$(SUFFIX)
PKG_PREFIX   := $(INSTALL_BASE)/$(PKG)
EXES         := plant controller recorder monitor hiflpc

# Stamps live inside the directories they describe, so deleting .venv or
# install/ by hand also invalidates them. The venv records its distribution in
# DISTRO_MARK; a venv of another distribution (or one made before the per-distribution
# set-up, without the mark) is recreated rather than having its ROS wheels swapped in place.
DISTRO_MARK    := $(VENV)/.hiflpc-ros-distro
DEPS_STAMP     := $(VENV)/.hiflpc-deps-$(ROS_DISTRO).stamp
EDITABLE_STAMP := $(VENV)/.hiflpc-editable.stamp
COLCON_STAMP   := $(INSTALL_BASE)/.hiflpc-colcon.stamp
SOURCES_LIST   := $(VENV)/.hiflpc-sources.list

# Everything colcon copies into the install space.
PKG_SOURCES := $(shell find $(PKG) config resource -type f \
                 ! -path '*/__pycache__/*' ! -name '*.py[co]' 2>/dev/null | LC_ALL=C sort) \
               setup.py setup.cfg package.xml

# This machine's pip config lists local indexes that warn once per package
# ("Location 'file://...' is ignored"); drop only those lines.
PIP_QUIET := 2>&1 | { grep -v -E "^WARNING: Location 'file://[^']*' is ignored" || true; }

PYTEST_ARGS ?=
# What `make test` runs (e.g. TEST_PATHS=test/test_graph.py)
TEST_PATHS ?= test
# ROS_DOMAIN_ID for `make test`: random-ish per run (1..101) unless given.
TEST_ROS_DOMAIN_ID ?=

# The venv is the only ROS underlay: do not let a sourced ROS install or a
# parent process of another venv leak into builds and tests. The wheels'
# bootstrapper re-executes Python once to set LD_LIBRARY_PATH unless
# _ROS_WHEELS_BOOTSTRAP_COMPLETE is set, so an inherited one must go.
unexport PYTHONPATH AMENT_PREFIX_PATH COLCON_PREFIX_PATH _ROS_WHEELS_BOOTSTRAP_COMPLETE ROS_DISTRO

.PHONY: all setup test demo bench clean distclean constraints FORCE
.DEFAULT_GOAL := setup

all: setup

setup: $(COLCON_STAMP)

# 1. venv (of this distribution) + pinned dependencies
$(DEPS_STAMP): $(REQUIREMENTS) $(CONSTRAINTS)
	@if test -d $(VENV) && [ "$$(cat $(DISTRO_MARK) 2>/dev/null)" != "$(ROS_DISTRO)" ]; then \
	  echo "$(VENV) is not a $(ROS_DISTRO) venv ($$(cat $(DISTRO_MARK) 2>/dev/null || echo 'no distribution mark')): recreating it"; \
	  rm -rf $(VENV); fi
	@test -x $(VPY) || { echo "creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	@$(VPY) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "hiflpc_ros needs Python 3.11 (the ROS 2 wheels are cp311); remove $(VENV) and set PYTHON=python3.11")'
	@echo "$(ROS_DISTRO)" > $(DISTRO_MARK)
	@echo "pip install $(addprefix -r ,$(REQUIREMENTS)) -c $(CONSTRAINTS) (ROS 2 $(ROS_DISTRO), into $(VENV))"
	@set -o pipefail; $(VPIP) install --disable-pip-version-check -q $(addprefix -r ,$(REQUIREMENTS)) -c $(CONSTRAINTS) $(PIP_QUIET)
	@touch $@

# 2. editable install: `hiflpc` in .venv/bin and `import hiflpc_ros` use the work tree.
# PEP 660 (not legacy `setup.py develop`, which would obey setup.cfg's
# [develop] script_dir and put the scripts in .venv/lib/hiflpc_ros), built with
# the venv's pinned setuptools/wheel rather than whatever the index has today.
$(EDITABLE_STAMP): $(DEPS_STAMP) setup.py setup.cfg package.xml
	@echo "pip install -e . (into $(VENV))"
	@set -o pipefail; $(VPIP) install --disable-pip-version-check -q --no-deps --no-build-isolation --use-pep517 -e . $(PIP_QUIET)
	@test -x $(VENV)/bin/hiflpc || { echo "editable install put no hiflpc in $(VENV)/bin"; exit 1; }
	@touch $@

# List of source files; rewritten only when a file is added or removed, so
# that a deletion also triggers a clean rebuild of the install space.
$(SOURCES_LIST): FORCE
	@mkdir -p $(@D)
	@printf '%s\n' $(PKG_SOURCES) > $@.tmp
	@if cmp -s $@.tmp $@; then rm -f $@.tmp; else mv -f $@.tmp $@; fi

# 3. colcon install space, the one `ros2 run hiflpc_ros <exe>` would use
$(COLCON_STAMP): $(EDITABLE_STAMP) $(SOURCES_LIST) $(PKG_SOURCES)
	@$(COLCON) --log-base /dev/null list --base-paths . | grep -q "^$(PKG)[[:space:]].*(ros\.ament_python)$$" \
	  || { echo "colcon does not identify $(PKG) as ros.ament_python:"; $(COLCON) --log-base /dev/null list --base-paths .; exit 1; }
	rm -rf $(BUILD_BASE)/$(PKG) $(PKG_PREFIX)
	$(COLCON) --log-base $(LOG_BASE) build --base-paths . \
	  --build-base $(BUILD_BASE) --install-base $(INSTALL_BASE) \
	  --event-handlers console_direct- \
	  || { cat $(LOG_BASE)/latest_build/$(PKG)/stdout_stderr.log; exit 1; }
	@for exe in $(EXES); do \
	  test -x $(PKG_PREFIX)/lib/$(PKG)/$$exe || { echo "missing $(PKG_PREFIX)/lib/$(PKG)/$$exe"; exit 1; }; \
	done
	@test -f $(PKG_PREFIX)/share/ament_index/resource_index/packages/$(PKG) \
	  || { echo "missing ament index marker in $(PKG_PREFIX)"; exit 1; }
	@touch $@

test: setup
	@domain="$(TEST_ROS_DOMAIN_ID)"; domain="$${domain:-$$(( $$$$ % 101 + 1 ))}"; \
	echo "ROS 2 $(ROS_DISTRO) ($(VENV)), ROS_DOMAIN_ID=$$domain ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"; \
	ROS_DOMAIN_ID=$$domain ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST HIFLPC_INSTALL_BASE=$(abspath $(INSTALL_BASE)) \
	  $(VPY) -m pytest -q $(PYTEST_ARGS) $(TEST_PATHS)

demo: setup
	ROS_AUTOMATIC_DISCOVERY_RANGE=$${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST} $(VENV)/bin/hiflpc demo

bench: setup
	$(VPY) -m hiflpc_ros.tools.bench

# Regenerate constraints-$(ROS_DISTRO).txt from a fresh throwaway venv built from the
# requirements files alone (needs network access to the package index).
constraints:
	@set -o pipefail; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	$(PYTHON) -m venv "$$tmp/venv" && \
	"$$tmp/venv/bin/python" -m pip install --disable-pip-version-check -q $(addprefix -r ,$(REQUIREMENTS)) $(PIP_QUIET) && \
	{ echo "# Full freeze of a venv built with: pip install $(addprefix -r ,$(REQUIREMENTS))"; \
	  echo "# (Python 3.11, x86_64 Linux, ROS 2 $(ROS_DISTRO)). Used as:"; \
	  echo "#   pip install $(addprefix -r ,$(REQUIREMENTS)) -c $(CONSTRAINTS)"; \
	  echo "# Regenerate: make constraints$(if $(SUFFIX), ROS_DISTRO=$(ROS_DISTRO))"; \
	  "$$tmp/venv/bin/python" -m pip freeze --all --exclude pip | LC_ALL=C sort -f; } > $(CONSTRAINTS).new && \
	mv $(CONSTRAINTS).new $(CONSTRAINTS) && echo "$(CONSTRAINTS) regenerated"

# Keeps the venvs; `distclean` removes them too (every distribution's).
clean:
	rm -rf $(foreach d,$(ROS_DISTROS),$(if $(filter jazzy,$(d)),build install log,build-$(d) install-$(d) log-$(d))) .pytest_cache *.egg-info
	find . -name __pycache__ -type d -not -path './.venv*/*' -prune -exec rm -rf {} +

distclean: clean
	rm -rf .venv $(patsubst %,.venv-%,$(filter-out jazzy,$(ROS_DISTROS)))

FORCE:
