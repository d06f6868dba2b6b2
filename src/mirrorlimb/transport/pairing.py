"""Pairing codes: a short numeric code the operator types on the headset instead of the token.

Socket-free: the web server (:mod:`mirrorlimb.transport.web`) calls :meth:`PairingCodes.new`
and :meth:`PairingCodes.exchange` with the current monotonic time, so every rule here is
testable with a scripted clock.

Rules (docs/web.md, "Pairing"):

- one code at a time, ``digits`` (6) decimal digits from :mod:`secrets`; a new code replaces
  the old one;
- a code is valid for ``ttl_ns`` (5 minutes) and for one successful exchange;
- a wrong, expired, used or malformed code gets the same answer (:attr:`PairStatus.WRONG`),
  and the comparison is one :func:`hmac.compare_digest` over equal-length bytes whether or not
  a code is active, so neither the answer nor its timing tells anything about the code;
- at most ``max_failures`` (5) wrong codes per client address within ``window_ns`` (1 minute):
  further attempts from that address, right or wrong, are refused (:attr:`PairStatus.LIMITED`)
  until the oldest failure leaves the window. A refused attempt is not compared at all.
"""

from __future__ import annotations

import enum
import secrets
from collections import deque
from collections.abc import Callable
from hmac import compare_digest
from typing import NamedTuple

NS_PER_S = 1_000_000_000
#: How long a code stays valid.
DEFAULT_TTL_NS = 300 * NS_PER_S
#: Wrong codes allowed per address within :data:`DEFAULT_WINDOW_NS`.
DEFAULT_MAX_FAILURES = 5
DEFAULT_WINDOW_NS = 60 * NS_PER_S
#: Addresses remembered at most; beyond it the one whose last failure is oldest is forgotten.
MAX_ADDRESSES = 4096


class PairStatus(enum.Enum):
    OK = "ok"
    WRONG = "wrong"
    LIMITED = "limited"


class PairCode(NamedTuple):
    code: str
    expires_ns: int


class PairOutcome(NamedTuple):
    status: PairStatus
    #: for LIMITED: seconds until this address may try again (rounded up); else 0
    retry_after_s: int


class PairingCodes:
    """The current pairing code and the per-address failure counts.

    ``randbelow`` draws the code (``secrets.randbelow``; tests pass a deterministic one).
    """

    def __init__(
        self,
        *,
        digits: int = 6,
        ttl_ns: int = DEFAULT_TTL_NS,
        max_failures: int = DEFAULT_MAX_FAILURES,
        window_ns: int = DEFAULT_WINDOW_NS,
        randbelow: Callable[[int], int] = secrets.randbelow,
    ) -> None:
        if not 4 <= digits <= 12:
            raise ValueError(f"digits must be 4..12, got {digits}")
        if ttl_ns <= 0 or window_ns <= 0 or max_failures < 1:
            raise ValueError(
                f"ttl_ns and window_ns must be > 0 and max_failures >= 1, got "
                f"{ttl_ns}, {window_ns}, {max_failures}"
            )
        self.digits = digits
        self.ttl_ns = ttl_ns
        self.max_failures = max_failures
        self.window_ns = window_ns
        self._randbelow = randbelow
        self._code: bytes | None = None
        self._expires_ns = 0
        # Compared against when no code is active, so that path costs the same.
        self._dummy = b"0" * digits
        self._failures: dict[str, deque[int]] = {}

    def new(self, now_ns: int) -> PairCode:
        """Draw a fresh code valid from ``now_ns``; the previous one stops working."""
        code = str(self._randbelow(10**self.digits)).zfill(self.digits)
        self._code = code.encode()
        self._expires_ns = now_ns + self.ttl_ns
        return PairCode(code, self._expires_ns)

    def active(self, now_ns: int) -> bool:
        """Whether a code can still be exchanged."""
        return self._code is not None and now_ns < self._expires_ns

    def exchange(self, address: str, given: object, now_ns: int) -> PairOutcome:
        """Try ``given`` (what the client sent) from ``address``; OK uses the code up."""
        failures = self._failures.get(address)
        if failures is not None:
            while failures and failures[0] <= now_ns - self.window_ns:
                failures.popleft()
            if len(failures) >= self.max_failures:
                wait_ns = failures[0] + self.window_ns - now_ns
                return PairOutcome(PairStatus.LIMITED, max(1, -(-wait_ns // NS_PER_S)))
        candidate = _normalise(given, self.digits)
        active = self.active(now_ns)
        expected = self._code if active and self._code is not None else self._dummy
        match = compare_digest(candidate, expected)
        if match and active:
            self._code = None
            self._failures.pop(address, None)
            return PairOutcome(PairStatus.OK, 0)
        self._fail(address, now_ns)
        return PairOutcome(PairStatus.WRONG, 0)

    def _fail(self, address: str, now_ns: int) -> None:
        failures = self._failures.get(address)
        if failures is None:
            if len(self._failures) >= MAX_ADDRESSES:
                del self._failures[min(self._failures, key=self._last_failure_ns)]
            failures = self._failures[address] = deque()
        failures.append(now_ns)

    def _last_failure_ns(self, address: str) -> int:
        failures = self._failures[address]
        return failures[-1] if failures else 0


#: What a malformed guess is compared as: never equal to a code (codes are digits only), nor
#: to the stand-in compared when no code is active.
_WRONG_SHAPE = b"\x00"


def _normalise(given: object, digits: int) -> bytes:
    """The guess as ``digits`` ASCII bytes; anything else (not a string, other characters,
    another length) as a same-length value that matches no code. Spaces are ignored, so
    "123 456" as printed by ``serve`` works."""
    if isinstance(given, str):
        text = given.replace(" ", "")
        if len(text) == digits and text.isascii() and text.isdigit():
            return text.encode()
    return _WRONG_SHAPE * digits
