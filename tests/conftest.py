"""Shared pytest set-up: the ``device`` fixture and the command-line option that picks its devices.

A test that takes ``device`` runs once per selected Warp device, and its id names the device
(``test_rollout[cpu]``, ``test_rollout[cuda:0]``). The devices are, first found:

- ``pytest --devices=cpu,cuda:0``;
- the environment variable ``WARPCLOTH_TEST_DEVICES`` (same form; set but empty counts as unset);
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
_DEVICES = pytest.StashKey[list[str]]()  # the selection, once made


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--devices",
        default=None,
        help=f"comma-separated Warp devices for the `device` fixture, e.g. cpu,cuda:0 (default: ${DEVICES_ENV}, "
        "else cpu and cuda:0 where present)",
    )


@functools.cache
def _present_devices() -> tuple[str, ...]:
    # Here, not at import: collecting a test that needs no device should not start Warp. warpcloth first, so
    # that Warp starts as the package starts it (quietly, unless WARPCLOTH_WARP_LOG=1).
    import warp as wp

    import warpcloth  # noqa: F401

    wp.init()
    return tuple(d.alias for d in wp.get_devices())


def _environment_choice() -> str | None:
    return os.environ.get(DEVICES_ENV, "").strip() or None  # set but empty is unset, as a CI matrix may leave it


def _parse(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def selected_devices(config: pytest.Config) -> list[str]:
    """The Warp device names the ``device`` fixture runs over, in the order given."""
    option = config.getoption("--devices")
    text = option if option is not None else _environment_choice()
    present = _present_devices()
    if text is None:
        return [name for name in DEFAULT_CANDIDATES if name in present]
    requested = _parse(text)
    source = "--devices" if option is not None else DEVICES_ENV
    if not requested:
        raise pytest.UsageError(f"{source} names no device")
    missing = [name for name in requested if name not in present]
    if missing:
        raise pytest.UsageError(f"{source} names {', '.join(missing)}, not present here "
                                f"(present: {', '.join(present)})")
    return list(dict.fromkeys(requested))


def pytest_configure(config: pytest.Config) -> None:
    # An explicit choice is checked before collection, so a wrong name stops the run with a plain message; the
    # default waits for the first test that takes `device`, so a run that needs none does not start Warp here.
    if config.getoption("--devices") is not None or _environment_choice() is not None:
        config.stash[_DEVICES] = selected_devices(config)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "device" in metafunc.fixturenames:
        stash = metafunc.config.stash
        if _DEVICES not in stash:
            stash[_DEVICES] = selected_devices(metafunc.config)
        metafunc.parametrize("device", stash[_DEVICES], ids=stash[_DEVICES], indirect=True)


@pytest.fixture(scope="module")  # module-scoped, so that the module-scoped fixtures may take it too
def device(request: pytest.FixtureRequest) -> str:
    """A Warp device name (``"cpu"``, ``"cuda:0"``); the test runs once for each selected device."""
    return request.param
