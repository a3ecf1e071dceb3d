"""Who switches compilation (``GTFP_COMPILE``, the env's context, the default) and where graphs are cached."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch._inductor.config as inductor_config

from torch._inductor.runtime.cache_dir_utils import default_cache_dir

from gtfp._compile import compile_enabled, compile_settings, compiling, persistent_cache


def _unset(monkeypatch, *names: str) -> None:
    """Remove ``names`` from the environment for this test only (set first, so teardown restores)."""
    for name in names:
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)


def test_gtfp_compile_overrides_the_innermost_context(monkeypatch):
    _unset(monkeypatch, "GTFP_COMPILE")
    assert compile_enabled()  # outside any env: compiled, as before the env had a switch
    with compiling(False):
        assert not compile_enabled()
        with compiling(True):
            assert compile_enabled()
        assert not compile_enabled()
    assert compile_enabled()
    for forced, expected in (("0", False), ("", False), ("false", False), ("1", True)):
        monkeypatch.setenv("GTFP_COMPILE", forced)
        for context in (True, False):
            with compiling(context):
                assert compile_enabled() is expected, (forced, context)


def test_the_cache_and_settings_hold_only_inside_gtfps_compiled_calls(monkeypatch, tmp_path):
    """gtfp's compile settings never leak into the user's process: each is restored after the block."""
    import torch._dynamo.config as dynamo_config

    _unset(monkeypatch, "TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # what importing torch._dynamo writes
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    with inductor_config.patch(cpp_cache_precompile_headers=True), dynamo_config.patch(recompile_limit=8):
        assert persistent_cache() == tmp_path / "xdg" / "gtfp" / "inductor"
        with compile_settings() as directory:
            assert directory == tmp_path / "xdg" / "gtfp" / "inductor"
            assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(directory)
            assert inductor_config.cpp_cache_precompile_headers is False and dynamo_config.recompile_limit == 32
        assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == default_cache_dir()
        assert inductor_config.cpp_cache_precompile_headers is True and dynamo_config.recompile_limit == 8

    _unset(monkeypatch, "TORCHINDUCTOR_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # not absolute: ignored, as the XDG spec says
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    with compile_settings() as directory:
        assert directory == tmp_path / "home" / ".cache" / "gtfp" / "inductor"
    assert "TORCHINDUCTOR_CACHE_DIR" not in os.environ


@pytest.mark.parametrize("headers", ["1", "0"])
def test_the_cache_and_headers_the_user_set_are_kept(monkeypatch, tmp_path, headers):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS", headers)
    with inductor_config.patch(cpp_cache_precompile_headers=headers == "1"), compile_settings() as directory:
        assert directory == Path(tmp_path / "mine") == Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
        assert inductor_config.cpp_cache_precompile_headers is (headers == "1")
