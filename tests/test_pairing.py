"""transport.pairing: expiry, single use, replacement, per-address rate limit, uniform compare."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from mirrorlimb.transport import pairing
from mirrorlimb.transport.pairing import NS_PER_S, PairingCodes, PairStatus

T0 = 1_000 * NS_PER_S
A = "192.168.1.30"
B = "192.168.1.31"


def counter() -> Iterator[int]:
    n = 123456
    while True:
        yield n
        n += 1


def codes(**kw: Any) -> PairingCodes:
    it = counter()
    return PairingCodes(randbelow=lambda _n: next(it), **kw)


def test_a_code_is_six_digits_and_exchanges_once() -> None:
    p = codes()
    code = p.new(T0)
    assert code.code == "123456" and code.expires_ns == T0 + 300 * NS_PER_S
    assert p.exchange(A, "123456", T0 + 1).status is PairStatus.OK
    # Single use: the same code again, even from the same address, is wrong.
    assert p.exchange(A, "123456", T0 + 2).status is PairStatus.WRONG
    assert not p.active(T0 + 2)


def test_short_draws_are_zero_padded_and_spaces_are_ignored() -> None:
    p = PairingCodes(randbelow=lambda _n: 42)
    assert p.new(T0).code == "000042"
    assert p.exchange(A, "000 042", T0).status is PairStatus.OK


def test_a_code_expires_after_five_minutes() -> None:
    p = codes()
    p.new(T0)
    assert p.active(T0 + 300 * NS_PER_S - 1)
    assert p.exchange(A, "123456", T0 + 300 * NS_PER_S).status is PairStatus.WRONG


def test_a_new_code_replaces_the_old_one() -> None:
    p = codes()
    p.new(T0)
    assert p.new(T0 + 1).code == "123457"
    assert p.exchange(A, "123456", T0 + 2).status is PairStatus.WRONG
    assert p.exchange(A, "123457", T0 + 3).status is PairStatus.OK


def test_no_code_yet_answers_wrong_even_for_the_stand_in() -> None:
    p = codes()
    assert p.exchange(A, "000000", T0).status is PairStatus.WRONG
    assert p.exchange(A, "123456", T0).status is PairStatus.WRONG


@pytest.mark.parametrize(
    "guess",
    ["", "12345", "1234567", "12345a", "１２３４５６", None, 123456, ["123456"], "\x00" * 6],
)
def test_malformed_guesses_are_plain_wrong(guess: object) -> None:
    p = codes()
    p.new(T0)
    assert p.exchange(A, guess, T0).status is PairStatus.WRONG
    assert p.exchange(A, "123456", T0).status is PairStatus.OK


def test_five_wrong_codes_per_minute_per_address_then_refusal() -> None:
    p = codes()
    p.new(T0)
    for k in range(5):
        assert p.exchange(A, "000000", T0 + k * NS_PER_S).status is PairStatus.WRONG
    # The sixth attempt is refused without comparing, even with the right code.
    out = p.exchange(A, "123456", T0 + 10 * NS_PER_S)
    assert out.status is PairStatus.LIMITED
    assert out.retry_after_s == 50  # the first failure leaves the window at T0 + 60 s
    # Another address is not affected, and the code is still unused.
    assert p.exchange(B, "999999", T0 + 11 * NS_PER_S).status is PairStatus.WRONG
    # Once the oldest failure is a minute old, A has one attempt again.
    assert p.exchange(A, "123456", T0 + 60 * NS_PER_S - 1).status is PairStatus.LIMITED
    assert p.exchange(A, "123456", T0 + 60 * NS_PER_S).status is PairStatus.OK


def test_a_success_clears_the_address_failures() -> None:
    p = codes()
    p.new(T0)
    for _ in range(4):
        p.exchange(A, "000000", T0)
    assert p.exchange(A, "123456", T0).status is PairStatus.OK
    p.new(T0)
    for _ in range(5):
        assert p.exchange(A, "000000", T0).status is PairStatus.WRONG
    assert p.exchange(A, "000000", T0).status is PairStatus.LIMITED


def test_remembered_addresses_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pairing, "MAX_ADDRESSES", 3)
    p = codes(max_failures=1)
    p.new(T0)
    for k, addr in enumerate(["a", "b", "c", "d"]):
        p.exchange(addr, "000000", T0 + k)
    # "a" (oldest failure) was forgotten, "b" is still limited.
    assert p.exchange("b", "000000", T0 + 10).status is PairStatus.LIMITED
    assert p.exchange("a", "000000", T0 + 10).status is PairStatus.WRONG


def test_every_compared_guess_costs_one_equal_length_compare_digest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Right, wrong, malformed, used or no code: one compare_digest over two 6-byte values,
    so the work done does not depend on how close the guess is."""
    lengths: list[tuple[int, int]] = []
    real = pairing.compare_digest

    def recording(a: bytes, b: bytes) -> bool:
        lengths.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(pairing, "compare_digest", recording)
    p = codes()
    p.exchange(A, "123456", T0)  # no code yet
    p.new(T0)
    guesses = ["000000", "123450", "1", "12345678901234567890", None, "123456", "123456"]
    for k, guess in enumerate(guesses):
        p.exchange(f"10.0.0.{k}", guess, T0)
    assert lengths == [(6, 6)] * 8


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="digits"):
        PairingCodes(digits=2)
    with pytest.raises(ValueError, match="max_failures"):
        PairingCodes(max_failures=0)
