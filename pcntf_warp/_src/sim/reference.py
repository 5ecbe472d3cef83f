"""Reference implementation of the rollout model in array code, for NumPy and torch alike.

The same equations as ``kernels/rollout.py``, vectorised over the batch with one Python loop over substeps. It
is the oracle the tests compare the Warp kernel with, and the NumPy / torch autograd baselines of
``pcntf bench rollout``. Written once against a tiny array-namespace shim so that both libraries run the very same
code.
"""

from __future__ import annotations

import numpy as np

from kernels.layout import GROUND_FIELDS, PARAM_FIELDS, STATE_DIM

from .config import SimConfig

_P = {name: i for i, name in enumerate(PARAM_FIELDS)}
SDF, FRICTION, ROLLING = (GROUND_FIELDS.index(f) for f in ("sdf", "friction", "rolling_resistance"))
NEWTON_ITERATIONS = 6
LATERAL_ITERATIONS = 6
MIN_FRICTION_FORCE = 1e-3


class _Ops:
    """The handful of operations whose spelling differs between NumPy and torch."""

    def __init__(self, xp):
        self.xp = xp
        self.torch = xp.__name__ == "torch"

    def where(self, c, a, b):
        return self.xp.where(c, a, b)

    def clip(self, x, lo, hi):
        return self.xp.clamp(x, lo, hi) if self.torch else np.clip(x, lo, hi)

    def stack(self, xs, axis):
        return self.xp.stack(xs, dim=axis) if self.torch else np.stack(xs, axis=axis)

    def index(self, x):
        return x.long() if self.torch else x.astype(np.int64)

    def zeros_like(self, x):
        return self.xp.zeros_like(x)


def smooth_clamp(o: _Ops, x, limit, sharpness):
    """C1 clamp to ``[-limit, limit]`` (see ``kernels.rollout.smooth_clamp``)."""
    d = limit / sharpness
    a = abs(x)
    e = a - (limit - d)
    sign = o.xp.sign(x)
    # the identity band returns x itself: sign(x) * |x| would have derivative 0 at x = 0 under autograd
    return o.where(a >= limit + d, sign * limit, o.where(a > limit - d, sign * (a - e * e / (4.0 * d)), x))


def smooth_clamp_grad(o: _Ops, x, limit, sharpness):
    d = limit / sharpness
    a = abs(x)
    e = a - (limit - d)
    band = (a > limit - d) & (a < limit + d)
    sat = a >= limit + d
    dx = o.where(sat, 0.0 * a, o.where(band, 1.0 - e / (2.0 * d), 1.0 + 0.0 * a))
    dlim = o.where(sat, 1.0 + 0.0 * a, o.where(band, o.xp.sign(x) * (e * (1.0 - 1.0 / sharpness) / (2.0 * d)
                                                                       + e * e / (4.0 * d * limit)), 0.0 * a))
    return dx, dlim


def smooth_positive(o: _Ops, z, d):
    y = o.where(z <= -d, 0.0 * z, o.where(z < d, (z + d) * (z + d) / (4.0 * d), z))
    slope = o.where(z <= -d, 0.0 * z, o.where(z < d, (z + d) / (2.0 * d), 1.0 + 0.0 * z))
    return y, slope


def motor_torque(o: _Ops, w, w_ref, r, gain, stall, no_load, sharpness):
    raw = gain * (w_ref - w)
    driving = raw * w > 0
    y, slope = smooth_positive(o, 1.0 - abs(r * w) / no_load, 1.0 / sharpness)
    limit = o.where(driving, stall * (y + 1e-3), stall + 0.0 * w)
    dlimit_dw = o.where(driving, -stall * slope * r * o.xp.sign(w) / no_load, 0.0 * w)
    dx, dlim = smooth_clamp_grad(o, raw, limit, sharpness)
    return smooth_clamp(o, raw, limit, sharpness), -gain * dx + dlim * dlimit_dw


def rolling_torque(o: _Ops, w, r, c, v_roll):
    u = r * w
    rho = o.xp.sqrt(u * u + v_roll * v_roll)
    return -c * r * u / rho, -c * r * r * v_roll * v_roll / rho**3


def wheel_balance(o: _Ops, u_x, u_y, w_ref, w_guess, r, gain, stall, no_load, c_roll, fmax, v_slip, v_roll, sharp):
    """Quasi-static wheel (see ``kernels.rollout.wheel_pair_balance``): ``(f_x, f_y, w, tau_roll, k_x, c2, dw_du)``."""
    xp = o.xp
    big_f = o.where(fmax > MIN_FRICTION_FORCE, fmax, MIN_FRICTION_FORCE + 0.0 * fmax)
    big_s = xp.sqrt(u_y * u_y + v_slip * v_slip)
    s0 = r * w_guess - u_x
    f = big_f * s0 / xp.sqrt(s0 * s0 + big_s * big_s)
    lo, hi = -big_f, big_f
    tol = 1e-4 * r * big_f
    done = xp.zeros_like(f) > 1
    tr = g = 0.0 * f
    for _ in range(NEWTON_ITERATIONS):
        den = xp.sqrt(big_f * big_f - f * f)
        w = (u_x + big_s * f / den) / r
        tm, dtm = motor_torque(o, w, w_ref, r, gain, stall, no_load, sharp)
        tr_i, dtr = rolling_torque(o, w, r, c_roll, v_roll)
        g_i = -(dtm + dtr)
        chi = r * f - tm - tr_i
        dchi = r + g_i * big_s * big_f * big_f / (den**3 * r)
        hi = o.where(done | (chi <= 0), hi, f)
        lo = o.where(done | (chi > 0), lo, f)
        step = f - chi / dchi
        step = o.where((step < lo) | (step > hi), 0.5 * (lo + hi), step)
        tr, g = o.where(done, tr, tr_i), o.where(done, g, g_i)
        f = o.where(done, f, step)
        done = done | (abs(chi) < tol)
    den = xp.sqrt(big_f * big_f - f * f)
    s_x = big_s * f / den
    w = (u_x + s_x) / r
    ds_df = big_s * big_f * big_f / den**3
    rho = big_s * big_f / den
    k_x = g / (r * r + g * ds_df)
    return f, -big_f * u_y / rho, w, tr, k_x, rho * rho - u_y * u_y, r / (r * r + g * ds_df)


def lateral_force(o: _Ops, u, big_f, c2):
    rho = o.xp.sqrt(u * u + c2)
    return -big_f * u / rho, -big_f * c2 / rho**3


def lateral_step(o: _Ops, u0, m, h, big_f, c2_l, c2_r):
    """Backward-Euler lateral friction step (see ``kernels.rollout.lateral_step``): ``(u1, f_left, f_right)``."""
    xp = o.xp
    u = u0 / (1.0 + h * big_f * (1.0 / xp.sqrt(u0 * u0 + c2_l) + 1.0 / xp.sqrt(u0 * u0 + c2_r)) / m)
    zero = 0.0 * u0
    lo, hi = xp.minimum(u0, zero), xp.maximum(u0, zero)
    tol = 1e-6 * m * (abs(u0) + 1e-3)
    done = xp.zeros_like(u0) > 1
    for _ in range(LATERAL_ITERATIONS):
        f_l, df_l = lateral_force(o, u, big_f, c2_l)
        f_r, df_r = lateral_force(o, u, big_f, c2_r)
        chi = m * (u - u0) - h * (f_l + f_r)
        dchi = m - h * (df_l + df_r)
        hi = o.where(done | (chi <= 0), hi, u)
        lo = o.where(done | (chi > 0), lo, u)
        step = u - chi / dchi
        step = o.where((step < lo) | (step > hi), 0.5 * (lo + hi), step)
        u = o.where(done, u, step)
        done = done | (abs(chi) < tol)
    return u, lateral_force(o, u, big_f, c2_l)[0], lateral_force(o, u, big_f, c2_r)[0]


def reference_fields(grid, xp=np, **tensor_kw):
    """``[ny, nx, len(GROUND_FIELDS)]`` ground fields of a :class:`SceneGrid`, as ``rollout_reference`` takes them."""
    fields = np.stack([getattr(grid, f) for f in GROUND_FIELDS], axis=-1)
    return fields if xp is np else xp.tensor(fields, **tensor_kw)


def ground_sample(o: _Ops, grid_fields, origin, res, p_x, p_y):
    """Bilinear ground fields and the sdf gradient at points; ``grid_fields[ny, nx, len(GROUND_FIELDS)]`` of one
    world (``sim.reference_fields`` stacks them)."""
    ny, nx = grid_fields.shape[:2]
    fx = o.clip((p_x - origin[0]) / res - 0.5, 0.0, float(nx - 1))
    fy = o.clip((p_y - origin[1]) / res - 0.5, 0.0, float(ny - 1))
    x0 = o.index(o.clip(o.xp.floor(fx), 0, max(nx - 2, 0)))
    y0 = o.index(o.clip(o.xp.floor(fy), 0, max(ny - 2, 0)))
    x1 = o.index(o.clip(x0 + 1, 0, nx - 1))
    y1 = o.index(o.clip(y0 + 1, 0, ny - 1))
    tx, ty = (fx - x0)[:, None], (fy - y0)[:, None]
    f00, f10, f01, f11 = grid_fields[y0, x0], grid_fields[y0, x1], grid_fields[y1, x0], grid_fields[y1, x1]
    value = (f00 * (1 - tx) + f10 * tx) * (1 - ty) + (f01 * (1 - tx) + f11 * tx) * ty
    tx, ty = tx[:, 0], ty[:, 0]
    dsdx = ((f10[:, SDF] - f00[:, SDF]) * (1 - ty) + (f11[:, SDF] - f01[:, SDF]) * ty) / res
    dsdy = ((f01[:, SDF] - f00[:, SDF]) * (1 - tx) + (f11[:, SDF] - f10[:, SDF]) * tx) / res
    return value, dsdx, dsdy


def rollout_reference(xp, grid_fields, origin, res, params, commands, prev_command, state0,
                      config: SimConfig = SimConfig()):
    """Roll out a batch on one world with array library ``xp`` (``numpy`` or ``torch``).

    ``grid_fields[ny, nx, 3]`` holds ``(sdf, mu, C_rr)``; other arguments as :func:`~.rollout.simulate` (``params``
    ``[B, P]``, ``prev_command [B, H, 2]``). Returns ``(substates [B, T*S+1, 10], energy [B, T*S, 4],
    contact [B, T*S])``.
    """
    o = _Ops(xp)
    if prev_command.ndim == 2:  # a single command: one step of history
        prev_command = prev_command[:, None]
    col = {name: params[:, i] for name, i in _P.items()}
    m, inertia, base, r = col["mass"], col["yaw_inertia"], col["wheel_base"], col["wheel_radius"]
    gain, stall, no_load = col["servo_gain"], col["max_wheel_torque"], col["motor_no_load_speed"]
    sharp, dt, steps, h = config.clamp_sharpness, config.dt, commands.shape[1], config.h
    max_dref = col["max_accel"] * h / r
    normal = 0.5 * m * config.gravity
    hb = 0.5 * base
    rows = xp.arange(commands.shape[0])

    state = [state0[:, k] for k in range(STATE_DIM)]
    states, energies, contacts = [o.stack(state, 1)], [], []
    for j in range(steps * config.substeps):
        x, y, psi, vx, vy, om, wl, wr, ref_l, ref_r = state
        ci = xp.floor((j * h - col["actuation_delay"]) / dt + 1e-4)
        history = prev_command[rows, o.index(o.clip(prev_command.shape[1] + ci, 0, prev_command.shape[1] - 1))]
        cmd = o.where((ci >= 0)[:, None], commands[rows, o.index(o.clip(ci, 0, steps - 1))], history)
        v_c = smooth_clamp(o, cmd[:, 0], col["max_speed"], sharp)
        w_c = smooth_clamp(o, cmd[:, 1], col["max_yaw_rate"], sharp)
        ref_l1 = ref_l + smooth_clamp(o, (v_c - hb * w_c) / r - ref_l, max_dref, sharp)
        ref_r1 = ref_r + smooth_clamp(o, (v_c + hb * w_c) / r - ref_r, max_dref, sharp)

        g, _, _ = ground_sample(o, grid_fields, origin, res, x, y)
        fmax = xp.maximum(g[:, FRICTION], 0.0 * g[:, FRICTION]) * col["friction_scale"] * normal
        c_roll = xp.maximum(g[:, ROLLING], 0.0 * g[:, ROLLING]) * col["rolling_scale"] * normal
        c, s = xp.cos(psi + h * om), xp.sin(psi + h * om)  # the frame the substep ends in
        q = [c * vx + s * vy, -s * vx + c * vy, om]
        wheels = []
        for sign, w_prev, ref in ((-1.0, wl, ref_l1), (1.0, wr, ref_r1)):
            arm = sign * hb  # rolling speed of this wheel: u_long + arm * omega
            fx, fy, w, tr, kx, c2, dw = wheel_balance(o, q[0] + arm * q[2], q[1], ref, w_prev, r, gain, stall,
                                                      no_load, c_roll, fmax, config.slip_velocity,
                                                      config.rolling_velocity, sharp)
            wheels.append(dict(arm=arm, fx=fx, fy=fy, w=w, tr=tr, kx=kx, c2=c2, dw=dw))
        # (M + h sum A^T diag(k) A) dq = h sum A^T f in (u_long, omega), in closed form; lateral: backward Euler
        k00 = m + h * sum(wd["kx"] for wd in wheels)
        k02 = h * sum(wd["arm"] * wd["kx"] for wd in wheels)
        k22 = inertia + h * sum(wd["arm"] ** 2 * wd["kx"] for wd in wheels)
        rhs0 = h * sum(wd["fx"] for wd in wheels)
        rhs2 = h * sum(wd["arm"] * wd["fx"] for wd in wheels)
        det = k00 * k22 - k02 * k02
        big_f = o.where(fmax > MIN_FRICTION_FORCE, fmax, MIN_FRICTION_FORCE + 0.0 * fmax)
        u_lat1, wheels[0]["fuy"], wheels[1]["fuy"] = lateral_step(o, q[1], m, h, big_f, wheels[0]["c2"],
                                                                  wheels[1]["c2"])
        dq = [(k22 * rhs0 - k02 * rhs2) / det, u_lat1 - q[1], (k00 * rhs2 - k02 * rhs0) / det]

        work = slip = rolling = 0.0
        for wd in wheels:
            du_x = dq[0] + wd["arm"] * dq[2]
            wd["w1"] = wd["w"] + wd["dw"] * du_x  # the balanced wheel speed follows the contact speed
            wm = 0.5 * (wd["w"] + wd["w1"])
            fux = wd["fx"] - wd["kx"] * du_x
            fuy = wd["fuy"]
            umx = q[0] + 0.5 * dq[0] + wd["arm"] * (q[2] + 0.5 * dq[2])
            umy = q[1] + 0.5 * dq[1]
            rolling = rolling - h * wd["tr"] * wm
            work = work + h * (r * fux - wd["tr"]) * wm
            slip = slip + h * (fux * (r * wm - umx) - fuy * umy)
        q1 = [q[p] + dq[p] for p in range(3)]
        vx1, vy1, om1 = c * q1[0] - s * q1[1], s * q1[0] + c * q1[1], q1[2]
        x1, y1, psi1 = x + h * vx1, y + h * vy1, psi + h * om1

        g1, gx, gy = ground_sample(o, grid_fields, origin, res, x1, y1)
        gap = g1[:, SDF] - col["footprint_radius"]
        hit = gap < 0
        norm = xp.sqrt(gx * gx + gy * gy + 1e-12)
        nx_, ny_ = gx / norm, gy / norm
        x1 = o.where(hit, x1 - gap * nx_, x1)
        y1 = o.where(hit, y1 - gap * ny_, y1)
        vn = vx1 * nx_ + vy1 * ny_
        inward = hit & (vn < 0)
        vx1 = o.where(inward, vx1 - vn * nx_, vx1)
        vy1 = o.where(inward, vy1 - vn * ny_, vy1)
        lost = o.where(inward, 0.5 * m * vn * vn, 0.0 * vn)

        state = [x1, y1, psi1, vx1, vy1, om1, wheels[0]["w1"], wheels[1]["w1"], ref_l1, ref_r1]
        states.append(o.stack(state, 1))
        energies.append(o.stack([work, slip, rolling, lost], 1))
        contacts.append(hit * 1.0)
    return o.stack(states, 1), o.stack(energies, 1), o.stack(contacts, 1)
