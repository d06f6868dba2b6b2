"""The UDP hand-stream receiver: the socket around :class:`~mirrorlimb.inputs.udp.HandStream`.

A thin asyncio adapter: binds ``cfg.host:cfg.port``, stamps each datagram with the monotonic
clock as it arrives and hands it to the socket-free core, which never raises for bad input
(every bad datagram is counted by reason, logged rate-limited and dropped; see
:mod:`mirrorlimb.inputs.udp` for the checks, in order).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

from mirrorlimb.config import UdpConfig
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.udp import HandStream

log = logging.getLogger(__name__)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, receiver: UdpHandReceiver) -> None:
        self._receiver = receiver

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._receiver.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._receiver.on_error(exc)


class UdpHandReceiver(HandStream):
    """Receives hand packets on ``cfg.host:cfg.port`` and fills ``hub.hand``.

    ``token`` keys MirrorLimb packets; ``clock_ns`` (monotonic ns) stamps datagrams as they
    arrive; the core (:class:`HandStream`) never reads it.
    """

    def __init__(
        self,
        cfg: UdpConfig,
        hub: InputHub,
        *,
        token: str,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__(cfg, hub, token=token)
        self._clock_ns = clock_ns
        self._transport: asyncio.DatagramTransport | None = None
        self._port = 0

    # -- lifecycle --------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind the socket (``port`` then tells the actual port); idempotent."""
        if self._transport is not None:
            return
        if self._legacy:
            log.warning(
                "UDP legacy mode: RealMirror's 729-byte hand packets are accepted WITHOUT "
                "authentication; anyone on the network can drive the hands"
            )
        if self._key is None and not self._legacy:
            log.warning("UDP receiver has no token: every MirrorLimb packet will fail its tag")
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=(self.cfg.host, self.cfg.port)
        )
        self._transport = transport
        self._port = int(transport.get_extra_info("sockname")[1])
        log.info("UDP hand receiver on %s:%d", self.cfg.host, self._port)

    @property
    def port(self) -> int:
        """The bound UDP port (0 before :meth:`start`)."""
        return self._port

    async def close(self) -> None:
        """Close the socket; idempotent."""
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()
            await asyncio.sleep(0)  # let the loop run connection_lost

    # -- datagrams --------------------------------------------------------------------------

    def on_datagram(self, data: bytes, addr: Any) -> None:
        """asyncio entry: stamp the datagram and handle it; never raises."""
        recv_ns = self._clock_ns()
        try:
            self.handle_datagram(data, addr, recv_ns)
        except Exception:  # a bug must not kill the endpoint; count it and go on
            self._drop("internal", recv_ns, "")
            log.exception("UDP hand packet handling failed")

    def on_error(self, exc: Exception) -> None:
        self._log.warning("socket_error", self._clock_ns(), "UDP socket error: %s", exc)

    def snapshot(self) -> dict[str, Any]:
        """The core's counters and the bound port."""
        return {"port": self._port, **super().snapshot()}
