import os

import pytest
import torch

# mpe2 imports pygame; keep it headless.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# Small tensors: one thread is fastest and keeps runs reproducible on a shared machine.
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items) -> None:
    """Tests that share a fixture wider than one test (a module's trained run or tiny
    sweep) share an xdist worker (``--dist loadgroup``, pyproject.toml): dealt to two
    workers, each would build the fixture again (minutes for the sweep fixtures). Only the
    tests' own fixtures count (pytest's session-wide ``tmp_path_factory`` would otherwise
    put every test that uses ``tmp_path`` in one group)."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        for name in info.names_closure:
            defs = info.name2fixturedefs.get(name)
            if defs and defs[-1].scope != "function" and defs[-1].baseid:
                item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}.{name}"))
