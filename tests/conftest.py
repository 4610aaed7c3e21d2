"""Shared pytest set-up: the ``device`` fixture and the command-line option that picks its devices.

A test that takes ``device`` runs once per selected Warp device, and its id names the device
(``test_rollout[cpu]``, ``test_rollout[cuda:0]``). The devices are, first found:

- ``pytest --devices=cpu,cuda:0``;
- the environment variable ``WARPCLOTH_TEST_DEVICES`` (same form);
- every device present among ``cpu`` and ``cuda:0`` (``cpu`` always is).

Naming a device that is not present is a usage error, not a skip: a run that asked for ``cuda:0`` and silently
tested the CPU alone would pass for the wrong reason.

The ``slow`` and ``codegen`` markers are registered in pyproject.toml and deselected by its ``addopts``; run them
with ``pytest -m slow``, ``pytest -m codegen`` or everything with ``pytest -m ""``.
"""

from __future__ import annotations

import functools
import os

import pytest

DEVICES_ENV = "WARPCLOTH_TEST_DEVICES"
DEFAULT_CANDIDATES = ("cpu", "cuda:0")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--devices",
        default=None,
        help=f"comma-separated Warp devices for the `device` fixture, e.g. cpu,cuda:0 (default: ${DEVICES_ENV}, "
        "else cpu and cuda:0 where present)",
    )


@functools.cache
def _present_devices() -> tuple[str, ...]:
    import warp as wp  # here, not at import: collecting a test that needs no device should not start Warp

    wp.init()
    return tuple(d.alias for d in wp.get_devices())


def _parse(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def selected_devices(config: pytest.Config) -> list[str]:
    """The Warp device names the ``device`` fixture runs over, in the order given."""
    option = config.getoption("--devices")
    text = option if option is not None else os.environ.get(DEVICES_ENV)
    present = _present_devices()
    if text is None:
        return [name for name in DEFAULT_CANDIDATES if name in present]
    requested = _parse(text)
    source = "--devices" if option is not None else DEVICES_ENV
    if not requested:
        raise pytest.UsageError(f"{source} names no device")
    missing = [name for name in requested if name not in present]
    if missing:
        raise pytest.UsageError(f"{source} names {', '.join(missing)}, not present here (present: {', '.join(present)})")
    return list(dict.fromkeys(requested))


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "device" in metafunc.fixturenames:
        devices = selected_devices(metafunc.config)
        metafunc.parametrize("device", devices, ids=devices, indirect=True)


@pytest.fixture(scope="session")  # session: a module-scoped fixture may take it too
def device(request: pytest.FixtureRequest) -> str:
    """A Warp device name (``"cpu"``, ``"cuda:0"``); the test runs once for each selected device."""
    return request.param
