"""Command admission (csm_ros.runner.intake): rate limits, one count per command, quiet logs."""

from __future__ import annotations

from csm_ros.runner.intake import LOG_INTERVAL, CommandIntake, RateLimit


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_rate_limit_passes_a_burst_then_the_rate():
    clock = FakeClock()
    limit = RateLimit(rate=10.0, burst=5, clock=clock)
    assert [limit.take() for _ in range(7)] == [True] * 5 + [False] * 2
    clock.t += 0.25  # 2.5 tokens
    assert [limit.take() for _ in range(3)] == [True, True, False]
    clock.t += 100.0  # never more than the burst
    assert sum(limit.take() for _ in range(20)) == 5


def test_every_command_ends_in_one_count_and_logs_stay_quiet():
    clock, lines = FakeClock(), []
    intake = CommandIntake(("impulse", "projectile"), rate=100.0, burst=50, log=lines.append, clock=clock)
    admitted = 0
    for k in range(10_000):  # a flood within 1 s
        clock.t = k * 1e-4
        if intake.admit("projectile"):
            admitted += 1
            if k % 2:
                intake.accept("projectile")
            else:
                intake.reject("projectile", "64 projectiles fly already")
    accepted, rejected, limited, received = intake.counts()["topics"]["projectile"]
    assert received == 10_000 and accepted + rejected == received
    assert limited == 10_000 - admitted and 50 <= admitted <= 50 + 100 * 1.0 + 1
    assert len(lines) <= 1.0 / LOG_INTERVAL + 1  # one warning per interval, not one per command
    clock.t += LOG_INTERVAL
    intake.reject("projectile", "bad")
    assert "more rejected on 'projectile' since the last report" in lines[-1]
    assert intake.counts()["topics"]["impulse"] == (0, 0, 0, 0)
    assert intake.counts()["rejected"] == rejected + 1


def test_configure_changes_the_rate():
    clock = FakeClock()
    intake = CommandIntake(("impulse",), rate=1.0, burst=1, log=lambda s: None, clock=clock)
    assert intake.admit("impulse") and not intake.admit("impulse")
    intake.configure(rate=1000.0, burst=10)
    clock.t += 1.0
    assert sum(intake.admit("impulse") for _ in range(20)) == 10
