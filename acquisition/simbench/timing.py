"""Which ``[sim] time_scale`` the bench's timing limits can sustain (refused at start above it).

The simulated arm server counts its watchdog and lease in *sim* seconds, so at time scale X they
last 1/X as long on the wall clock, while everything on the daemon's side stays wall time: the
keep-alive is written from the daemon's event loop, which the supervisor lets lag up to
``supervisor.loop_lag_limit_s`` before it stops the arm itself (the e-stop heartbeat and the arm
state's age are wall time at both ends and do not scale). A watchdog shorter on the wall than that
lag trips on scheduling the station calls normal: at ``--time-scale 10`` the product's 100 ms
watchdog leaves 10 ms per keep-alive and every scan ended within seconds on a watchdog fault.

Refused rather than adapted: stretching the watchdog in sim time would let the simulated arm run
X times further after a lost link than the real one, which is what the fault tests measure.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import ValidationError

from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova.client import KEEPALIVE_FRACTION
from woundscan.drivers.kinova.server import ArmServerConfig


@dataclass(frozen=True)
class TimeScaleBudget:
    time_scale: float
    watchdog_s: float  # sim seconds (the arm server's [server] watchdog_timeout_s)
    lease_s: float  # sim seconds
    loop_lag_limit_s: float  # wall seconds
    keepalive_period_s: float  # wall seconds, at this time scale

    @property
    def watchdog_wall_s(self) -> float:
        return self.watchdog_s / self.time_scale

    @property
    def max_time_scale(self) -> float:
        # the lease is >= the watchdog (ArmServerConfig), so the watchdog is the binding limit. At the
        # limit a stall just under the loop-lag limit can still miss the watchdog by one keep-alive
        # period (a fifth of it); either way the arm stops, only the recorded reason differs.
        return min(self.watchdog_s, self.lease_s) / self.loop_lag_limit_s

    @property
    def sustainable(self) -> bool:
        return self.time_scale <= self.max_time_scale * (1 + 1e-9)

    def refusal(self) -> str:
        return (f"time scale {self.time_scale:g} is more than the bench's timing limits sustain "
                f"(at most {self.max_time_scale:.3g}): the arm server's watchdog "
                f"{self.watchdog_s * 1000:.0f} ms counts sim time, {self.watchdog_wall_s * 1000:.1f} ms of wall "
                f"time (a keep-alive every {self.keepalive_period_s * 1000:.1f} ms), less than the "
                f"{self.loop_lag_limit_s * 1000:.0f} ms event-loop lag the supervisor allows the keep-alive's "
                f"loop; use --time-scale {self.max_time_scale:.3g} or less, or raise "
                f"sim.arm_server.watchdog_timeout_s to {self.loop_lag_limit_s * self.time_scale:g} "
                f"(and lease_timeout_s with it)")


def time_scale_budget(cfg) -> TimeScaleBudget:
    """The timing numbers of a bench run of ``cfg`` (a ``WoundscanConfig`` with a ``[sim]`` section)."""
    try:
        server = ArmServerConfig(**cfg.sim.arm_server)
    except ValidationError as e:
        raise ConfigError(f"sim.arm_server: {e.errors()[0]['loc'][0]}: {e.errors()[0]['msg']}") from None
    scale = float(cfg.sim.time_scale)
    return TimeScaleBudget(scale, server.watchdog_timeout_s, server.lease_timeout_s,
                           cfg.supervisor.loop_lag_limit_s,
                           max(0.001, server.watchdog_timeout_s * KEEPALIVE_FRACTION / scale))


def check_time_scale(cfg) -> TimeScaleBudget:
    """Refuse (ConfigError, one line) a bench whose arm server this station's timing cannot keep alive."""
    budget = time_scale_budget(cfg)
    if not budget.sustainable:
        raise ConfigError(budget.refusal())
    return budget
