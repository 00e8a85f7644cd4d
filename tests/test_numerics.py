"""The numerics every miucb process shares (miucb_world/__init__.py): numpy without its AVX-512
kernels and OpenBLAS with its AVX2 ones, so that a seed is the same mission on machines with and
without AVX-512."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from miucb_world import AVX512, NUMPY_ENV, OPENBLAS_ENV, openblas_core

FEATURES = ("import json, os, miucb_world; "
            "print(json.dumps([miucb_world.avx512_in_use(), os.environ.get(E, ''), "
            "os.environ.get('OPENBLAS_CORETYPE')]))")


def _child(code: str, env: dict[str, str]) -> tuple[list[str], str, str | None]:
    out = subprocess.run([sys.executable, "-c", f"E = {NUMPY_ENV!r}; "
                          + code], capture_output=True, text=True, env=env, timeout=60,
                         check=True).stdout
    on, value, blas = json.loads(out.splitlines()[-1])
    return on, value, blas


def test_a_miucb_process_loads_numpy_without_avx512_and_keeps_the_users_setting():
    env = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, OPENBLAS_ENV)}
    on, value, blas = _child("import deploy; import numpy; " + FEATURES, env)
    assert on == [] and value.split(",") == list(AVX512)
    assert blas == openblas_core()
    on, value, blas = _child("import miucb_agent; " + FEATURES,
                             {**env, NUMPY_ENV: "AVX512_SPR", OPENBLAS_ENV: "Zen"})
    assert on == [] and value.split(",")[0] == "AVX512_SPR" and set(AVX512) <= set(
        value.split(","))
    assert blas == "Zen"


def test_numpy_loaded_first_is_left_alone_but_the_processes_it_starts_are_pinned():
    """A program that imported numpy before miucb keeps numpy's choice (pin_numpy_simd says
    whether that is the shared one); what it starts, such as `miucb up`'s processes, is pinned."""
    env = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, OPENBLAS_ENV)}
    parent = ("import subprocess, sys, json, numpy, miucb_world; "
              "mine = miucb_world.avx512_in_use(); "
              "assert miucb_world.pin_numpy_simd() is (not mine), mine; "
              "print(subprocess.run([sys.executable, '-c', sys.argv[1]], capture_output=True, "
              "text=True, check=True).stdout)")
    child = f"E = {NUMPY_ENV!r}; import numpy; " + FEATURES  # numpy first: only the env pins it
    out = subprocess.run([sys.executable, "-c", parent, child], capture_output=True, text=True,
                         env=env, timeout=60, check=True).stdout
    on, value, blas = json.loads(out.strip().splitlines()[-1])
    assert on == [] and set(AVX512) <= set(value.split(","))
    assert blas == openblas_core()


@pytest.mark.slow
def test_the_readmes_mission_is_what_the_readme_prints():
    """`miucb up paper-two-robots` on seed 1 as the README shows it (in-process, which equals
    it): on an AVX-512 machine with numpy's AVX-512 kernels it was another mission (3/3)."""
    from deploy.simulate import simulate
    from miucb_world.kernel.scenario import load_scenario

    from .conftest import TEAMS

    res = simulate(load_scenario(TEAMS / "paper-two-robots.yaml"), 1).to_json()
    assert res["steps"] == 40 and res["confirmed"] == 2
    got = sorted((c["robot"], c["step"]) for c in res["confirmations"])
    assert got == [("green", 25), ("red", 14)], res["confirmations"]
