"""PD with velocity and acceleration feedforward: a controller plug-in for hilservo.

    hilservo demo --controller examples/pd_feedforward.py:PdFeedforward --param wn=150
"""

import math


class PdFeedforward:
    """u = Jn a_d + Bn v_d + f_M sign(v_d) + Kp e + Kd (v_d - v), critically damped at wn (rad/s)."""

    name = "pd-ff"

    def __init__(self, ctx):
        wn = float(ctx.params.get("wn", 200.0))
        self.kp = ctx.nominal.jn * wn**2
        self.kd = 2.0 * ctx.nominal.jn * wn - ctx.nominal.bn  # the plant's own damping supplies Bn
        self.jn, self.bn, self.fm = ctx.nominal.jn, ctx.nominal.bn, ctx.friction_v
        self.pos, self.vel, self.acc = ctx.desired_pos, ctx.desired_vel, ctx.desired_acc

    def reset(self):
        pass

    def step(self, k, y, v):
        vd = self.vel[k]
        feedforward = self.jn * self.acc[k] + self.bn * vd + math.copysign(self.fm, vd) * (vd != 0.0)
        return feedforward + self.kp * (self.pos[k] - y) + self.kd * (vd - v)
