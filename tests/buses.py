"""Bus parametrisation shared by every test that talks over CAN.

The same test runs on two buses:

- ``remote``: a :class:`runtime.bus.RemoteBridge` (python-can-remote protocol on
  127.0.0.1, default server, one per test session) -- runs everywhere;
- ``socketcan``: the kernel's vcan0 -- runs where it exists (inside
  ``scripts/uml-vcan.sh``), skipped elsewhere with the reason.

How to use it in a test module::

    from tests.buses import bus_pair, bus_spec, remote_bridge  # noqa: F401  (fixtures)

    def test_two_ends(bus_pair):
        a, b = bus_pair                     # two connected buses, shut down afterwards
        ...

    def test_processes(bus_spec):
        # hand the bus to child processes: flags or environment
        subprocess.run([..., *bus_spec.cli_args()], env={**os.environ, **bus_spec.env()})
        with bus_spec.open() as bus:        # a bus for the test itself
            ...

Import all three names: ``bus_pair`` needs ``bus_spec``, whose remote case needs
``remote_bridge`` (session-scoped; tests/conftest.py ``no_leaks`` starts it before its
snapshot of child processes). ``bridge_spec`` is the bridge alone, for a test of logic
that the bus only carries.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import can
import pytest

from runtime.bus import DEFAULT_CHANNEL, RemoteBridge, open_bus, socketcan_problem

#: The parametrisation: every bus-parametrised test runs once per kind; the socketcan
#: case carries the ``socketcan`` marker, so ``-m socketcan`` selects it (inside UML) and
#: ``-m "not socketcan"`` leaves it out.
BUS_KINDS = ("remote", "socketcan")
BUS_PARAMS = [pytest.param("remote", id="remote"),
              pytest.param("socketcan", id="socketcan", marks=pytest.mark.socketcan)]


@dataclasses.dataclass(frozen=True)
class BusSpec:
    """Which bus a parametrised test uses, in the forms a test or a child process needs."""

    kind: str
    interface: str
    channel: str

    def open(self, **kwargs: Any) -> can.BusABC:
        """Open one bus end (options such as ``receive_own_messages`` pass through)."""
        return open_bus(interface=self.interface, channel=self.channel, **kwargs)

    def cli_args(self) -> list[str]:
        """``["-i", INTERFACE, "-c", CHANNEL]`` for a tool built on add_bus_arguments."""
        return ["-i", self.interface, "-c", self.channel]

    def env(self) -> dict[str, str]:
        """``CAN_INTERFACE`` / ``CAN_CHANNEL`` for a child process."""
        return {"CAN_INTERFACE": self.interface, "CAN_CHANNEL": self.channel}


@pytest.fixture(scope="session")
def remote_bridge() -> Iterator[RemoteBridge]:
    """One loopback bridge for the whole session (clients must shut down per test)."""
    with RemoteBridge() as bridge:
        yield bridge


@pytest.fixture(params=BUS_PARAMS)
def bus_spec(request: pytest.FixtureRequest) -> BusSpec:
    """The bus of this parametrisation; skips socketcan where vcan0 is missing.

    The bridge is requested only for the remote case: the socketcan tier (UML, one vCPU)
    never starts a bridge it does not use (its start-up there once took over 20 s).
    """
    if request.param == "remote":
        return BusSpec("remote", "remote", request.getfixturevalue("remote_bridge").url)
    problem = socketcan_problem(DEFAULT_CHANNEL)
    if problem is not None:
        pytest.skip(f"socketcan {DEFAULT_CHANNEL} not available ({problem}); "
                    f"run under scripts/uml-vcan.sh to test it")
    return BusSpec("socketcan", "socketcan", DEFAULT_CHANNEL)


@pytest.fixture
def bridge_spec(remote_bridge: RemoteBridge) -> BusSpec:
    """The loopback bridge alone, for a test of logic the bus only carries (a mode rule, a
    trip): its socketcan run would check nothing the bus-parametrised tests beside it do
    not, at some 20 s each in the single-vCPU socketcan tier."""
    return BusSpec("remote", "remote", remote_bridge.url)


@pytest.fixture
def bus_pair(bus_spec: BusSpec) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two connected ends of the bus under test; both shut down after the test."""
    with bus_spec.open() as first, bus_spec.open() as second:
        yield first, second
