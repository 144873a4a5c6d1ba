"""Shared pytest configuration."""

from __future__ import annotations

import logging
import os

import pytest


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "docs: slow documentation tests (tutorials as scripts and notebooks, the Sphinx "
        "build and the headless-browser check); deselect with -m 'not docs'",
    )


@pytest.fixture
def restore_cli_state():
    """Undo what the CLI's ``main`` configures: logging and TorchRL's env variables."""
    root = logging.getLogger()
    handlers, level, env = root.handlers[:], root.level, dict(os.environ)
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    os.environ.clear()
    os.environ.update(env)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module of tiny-tensor tests (intra-op threads only add contention)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
