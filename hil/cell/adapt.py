"""What the cheaper arms may change in the insertion cell, as a mixin of `InsertionCellEnv`
(the `AdaptableCell` half of `hil.cell.protocol`): the fixture estimate's correction (the
calibration arm) and the controller's gains (the tuning arm), with the instability guard that
restores the approved gains when tuned ones make the contact oscillate."""

from __future__ import annotations

from hil.cell.model import PANDA_Q_HOME

__all__ = ["CellAdaptation"]


class CellAdaptation:
    """Needs from the env: cfg, controller, params, _estimate, _correction, _gains, _tuned,
    _gain_fallback, _force_hist, _steps."""

    @property
    def estimate(self) -> tuple[float, float, float]:
        ex, ey, _, _, eyaw = self._estimate
        return ex, ey, eyaw

    @property
    def calibrated_estimate(self) -> tuple[float, float, float]:
        if self.params is None:
            return self.estimate
        return tuple(e - c for e, c in zip(self.params.fixture_estimate, self._correction))  # type: ignore

    def recalibrate(self, correction: tuple[float, float, float]) -> None:
        self._correction = tuple(float(c) for c in correction)  # type: ignore[assignment]

    def set_gains(self, gains) -> bool:
        if self._gain_fallback:
            return False
        if gains != self._gains:
            self._gains = gains
            self.controller.set_gains(gains, PANDA_Q_HOME)
            self._tuned = gains != self.cfg.controller
        return True

    @property
    def gains(self):
        return self._gains

    @property
    def approved_gains(self):
        return self.cfg.controller

    @property
    def gain_fallback(self) -> str:
        return self._gain_fallback

    def _guard_gains(self, force: float) -> str:
        """The instability fallback: with gains other than the approved ones, a wrist force that
        swings by more than `gain_guard_swing_n` with alternating sign on consecutive steps (contact
        oscillation) restores the approved gains now, before the next step's physics."""
        f1, f2 = self._force_hist
        self._force_hist = (force, f1)
        limit = self.cfg.gain_guard_swing_n
        if limit <= 0 or not self._tuned or self._gain_fallback:
            return ""
        d_now, d_before = force - f1, f1 - f2
        if d_now * d_before < 0 and min(abs(d_now), abs(d_before)) > limit:
            why = f"step {self._steps}: wrist force swung {d_before:+.0f} then {d_now:+.0f} N (> {limit:.0f} N)"
            self._restore_gains(why)
            return why
        return ""

    def _restore_gains(self, why: str) -> None:
        if self._gains != self.cfg.controller:
            self._gains = self.cfg.controller
            self.controller.set_gains(self._gains, PANDA_Q_HOME)
        self._tuned = False
        if why:
            self._gain_fallback = why
