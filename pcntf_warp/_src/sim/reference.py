"""Reference implementation of the rollout model in array code, for NumPy and torch alike.

The same equations as ``kernels/rollout.py``, vectorised over the batch with one Python loop over substeps. It
is the oracle the tests compare the Warp kernel with, and the NumPy / torch autograd baselines of
``pcntf bench rollout``. Written once against a tiny array-namespace shim so that both libraries run the very same
code.
"""

from __future__ import annotations

import numpy as np

from .rollout import PARAM_FIELDS, STATE_DIM, SimConfig

_P = {name: i for i, name in enumerate(PARAM_FIELDS)}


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

    def floor_int(self, x):
        return self.xp.floor(x).long() if self.torch else np.floor(x).astype(np.int64)

    def minimum(self, a, b):
        return self.xp.minimum(a, b)

    def maximum(self, a, b):
        return self.xp.maximum(a, b)


def smooth_clamp(o: _Ops, x, limit, sharpness):
    """C1 clamp to ``[-limit, limit]`` (see ``kernels.rollout.smooth_clamp``)."""
    d = limit / sharpness
    a = abs(x)
    e = a - (limit - d)
    y = o.where(a >= limit + d, limit + 0.0 * a, o.where(a > limit - d, a - e * e / (4.0 * d), a))
    return o.xp.sign(x) * y


def smooth_clamp_slope(o: _Ops, x, limit, sharpness):
    d = limit / sharpness
    a = abs(x)
    return o.where(a >= limit + d, 0.0 * a, o.where(a > limit - d, 1.0 - (a - (limit - d)) / (2.0 * d), 1.0 + 0.0 * a))


def smooth_positive(o: _Ops, z, d):
    return o.where(z <= -d, 0.0 * z, o.where(z < d, (z + d) * (z + d) / (4.0 * d), z))


def ground_sample(o: _Ops, grid_fields, origin, res, p_x, p_y):
    """Bilinear ``(sdf, mu, C_rr)`` and sdf gradient at points; ``grid_fields[ny, nx, 3]`` of one world."""
    ny, nx = grid_fields.shape[:2]
    fx = o.clip((p_x - origin[0]) / res - 0.5, 0.0, float(nx - 1))
    fy = o.clip((p_y - origin[1]) / res - 0.5, 0.0, float(ny - 1))
    x0 = o.minimum(o.floor_int(fx), max(nx - 2, 0) + 0 * o.floor_int(fx))
    y0 = o.minimum(o.floor_int(fy), max(ny - 2, 0) + 0 * o.floor_int(fy))
    x1 = o.minimum(x0 + 1, nx - 1 + 0 * x0)
    y1 = o.minimum(y0 + 1, ny - 1 + 0 * y0)
    tx, ty = (fx - x0)[:, None], (fy - y0)[:, None]
    f00, f10, f01, f11 = grid_fields[y0, x0], grid_fields[y0, x1], grid_fields[y1, x0], grid_fields[y1, x1]
    value = (f00 * (1 - tx) + f10 * tx) * (1 - ty) + (f01 * (1 - tx) + f11 * tx) * ty
    tx, ty = tx[:, 0], ty[:, 0]
    dsdx = ((f10[:, 0] - f00[:, 0]) * (1 - ty) + (f11[:, 0] - f01[:, 0]) * ty) / res
    dsdy = ((f01[:, 0] - f00[:, 0]) * (1 - tx) + (f11[:, 0] - f10[:, 0]) * tx) / res
    return value, dsdx, dsdy


def rollout_reference(xp, grid_fields, origin, res, params, commands, prev_command, state0,
                      config: SimConfig = SimConfig()):
    """Roll out a batch on one world with array library ``xp`` (``numpy`` or ``torch``).

    ``grid_fields[ny, nx, 3]`` holds ``(sdf, mu, C_rr)``; other arguments as :func:`~.rollout.simulate` (``params``
    ``[B, P]``). Returns ``(substates [B, T*S+1, 10], energy [B, T*S, 4], contact [B, T*S])``.
    """
    o = _Ops(xp)
    col = {name: params[:, i] for name, i in _P.items()}
    m, inertia, base, r = col["mass"], col["yaw_inertia"], col["wheel_base"], col["wheel_radius"]
    j_w, gain, stall, no_load = col["wheel_inertia"], col["servo_gain"], col["max_wheel_torque"], col["motor_no_load_speed"]
    sharp, dt, steps = config.clamp_sharpness, config.dt, commands.shape[1]
    h = config.h
    max_dref = col["max_accel"] * h / r
    normal = 0.5 * m * config.gravity
    v_slip, v_roll = config.slip_velocity, config.rolling_velocity
    half_b = 0.5 * base

    state = [state0[:, k] for k in range(STATE_DIM)]
    states, energies, contacts = [o.stack(state, 1)], [], []
    for j in range(steps * config.substeps):
        x, y, psi, vx, vy, om, wl, wr, ref_l, ref_r = state
        ci = xp.floor((j * h - col["actuation_delay"]) / dt + 1e-4)
        ci_idx = o.clip(ci, 0, steps - 1)
        ci_idx = ci_idx.long() if o.torch else ci_idx.astype(np.int64)
        rows = xp.arange(commands.shape[0])
        active = (ci >= 0)[:, None]
        cmd = o.where(active, commands[rows, ci_idx], prev_command)
        v_c = smooth_clamp(o, cmd[:, 0], col["max_speed"], sharp)
        w_c = smooth_clamp(o, cmd[:, 1], col["max_yaw_rate"], sharp)
        ref_l1 = ref_l + smooth_clamp(o, (v_c - half_b * w_c) / r - ref_l, max_dref, sharp)
        ref_r1 = ref_r + smooth_clamp(o, (v_c + half_b * w_c) / r - ref_r, max_dref, sharp)

        g, _, _ = ground_sample(o, grid_fields, origin, res, x, y)
        fmax = o.maximum(g[:, 1], 0.0 * g[:, 1]) * col["friction_scale"] * normal
        c_roll = o.maximum(g[:, 2], 0.0 * g[:, 2]) * col["rolling_scale"] * normal
        c, s = xp.cos(psi), xp.sin(psi)
        u_long, u_lat = c * vx + s * vy, -s * vx + c * vy

        def wheel(w_i, ref_i, sign):
            # sign = -1 for the left wheel (+b/2), +1 for the right wheel (-b/2): u_wheel = u_long + sign b/2 omega
            sx, sy = r * w_i - (u_long + sign * half_b * om), -u_lat
            rho = xp.sqrt(sx * sx + sy * sy + v_slip * v_slip)
            fx, fy = fmax * sx / rho, fmax * sy / rho
            k = fmax / rho
            dxx, dxy, dyy = k * (1 - sx * sx / rho**2), -k * sx * sy / rho**2, k * (1 - sy * sy / rho**2)
            raw = gain * (ref_i - w_i)
            limit = o.where(raw * w_i > 0, stall * (smooth_positive(o, 1.0 - abs(r * w_i) / no_load, 1.0 / sharp) + 1e-3),
                            stall + 0.0 * raw)
            tm, dtm = smooth_clamp(o, raw, limit, sharp), -gain * smooth_clamp_slope(o, raw, limit, sharp)
            u = r * w_i
            rr = xp.sqrt(u * u + v_roll * v_roll)
            tr, dtr = -c_roll * r * u / rr, -c_roll * r * r * v_roll * v_roll / rr**3
            return dict(sign=sign, fx=fx, fy=fy, dxx=dxx, dxy=dxy, dyy=dyy, tm=tm, dtm=dtm, tr=tr, dtr=dtr,
                        gen=tm + tr - r * fx)

        wheels = [wheel(wl, ref_l1, -1.0), wheel(wr, ref_r1, 1.0)]
        # body generalised force, stiffness K_bb = M + h sum A^T D A, coupling c_i = -h r A^T D e_x
        gb = [sum(wd["fx"] for wd in wheels), sum(wd["fy"] for wd in wheels),
              sum(wd["sign"] * half_b * wd["fx"] for wd in wheels)]
        kbb = [[m + 0.0 * m, 0.0 * m, 0.0 * m], [0.0 * m, m + 0.0 * m, 0.0 * m], [0.0 * m, 0.0 * m, inertia + 0.0 * m]]
        cs, a_diag = [], []
        for wd in wheels:
            a0 = [1.0 + 0.0 * m, 0.0 * m, wd["sign"] * half_b]  # row x of A (row y is (0, 1, 0))
            dmat = [[wd["dxx"], wd["dxy"]], [wd["dxy"], wd["dyy"]]]
            arows = [a0, [0.0 * m, 1.0 + 0.0 * m, 0.0 * m]]
            for p in range(3):
                for q in range(3):
                    kbb[p][q] = kbb[p][q] + h * sum(arows[i][p] * dmat[i][k] * arows[k][q]
                                                    for i in range(2) for k in range(2))
            cs.append([-h * r * (arows[0][p] * dmat[0][0] + arows[1][p] * dmat[1][0]) for p in range(3)])
            a_diag.append(j_w + h * (r * r * wd["dxx"] - wd["dtm"] - wd["dtr"]))
        schur = [[kbb[p][q] - sum(cs[i][p] * cs[i][q] / a_diag[i] for i in range(2)) for q in range(3)]
                 for p in range(3)]
        rhs = [gb[p] * h - sum(cs[i][p] * h * wheels[i]["gen"] / a_diag[i] for i in range(2)) for p in range(3)]
        dq = _solve3(schur, rhs)
        dws = [(h * wheels[i]["gen"] - sum(cs[i][p] * dq[p] for p in range(3))) / a_diag[i] for i in range(2)]

        q0 = [u_long, u_lat, om]
        work = slip = rolling = 0.0
        for wd, w_i, dw in zip(wheels, (wl, wr), dws):
            du_x = dq[0] + wd["sign"] * half_b * dq[2]
            ds_x, ds_y = r * dw - du_x, -dq[1]
            fux = wd["fx"] + wd["dxx"] * ds_x + wd["dxy"] * ds_y
            fuy = wd["fy"] + wd["dxy"] * ds_x + wd["dyy"] * ds_y
            wm = w_i + 0.5 * dw
            um_x = (q0[0] + 0.5 * dq[0]) + wd["sign"] * half_b * (q0[2] + 0.5 * dq[2])
            um_y = q0[1] + 0.5 * dq[1]
            work = work + h * (wd["tm"] + wd["dtm"] * dw) * wm
            slip = slip + h * (fux * (r * wm - um_x) + fuy * (-um_y))
            rolling = rolling - h * (wd["tr"] + wd["dtr"] * dw) * wm
        q1 = [q0[p] + dq[p] for p in range(3)]
        vx1, vy1, om1 = c * q1[0] - s * q1[1], s * q1[0] + c * q1[1], q1[2]
        x1, y1, psi1 = x + h * vx1, y + h * vy1, psi + h * om1

        g1, gx, gy = ground_sample(o, grid_fields, origin, res, x1, y1)
        gap = g1[:, 0] - col["footprint_radius"]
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

        state = [x1, y1, psi1, vx1, vy1, om1, wl + dws[0], wr + dws[1], ref_l1, ref_r1]
        states.append(o.stack(state, 1))
        energies.append(o.stack([work, slip, rolling, lost], 1))
        contacts.append(hit * 1.0)
    return o.stack(states, 1), o.stack(energies, 1), o.stack(contacts, 1)


def _solve3(a, b):
    """Solve the batched 3x3 system ``a x = b`` (nested lists of arrays) by the adjugate."""
    c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1]
    c01 = a[1][2] * a[2][0] - a[1][0] * a[2][2]
    c02 = a[1][0] * a[2][1] - a[1][1] * a[2][0]
    det = a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02
    inv = [
        [c00, a[0][2] * a[2][1] - a[0][1] * a[2][2], a[0][1] * a[1][2] - a[0][2] * a[1][1]],
        [c01, a[0][0] * a[2][2] - a[0][2] * a[2][0], a[0][2] * a[1][0] - a[0][0] * a[1][2]],
        [c02, a[0][1] * a[2][0] - a[0][0] * a[2][1], a[0][0] * a[1][1] - a[0][1] * a[1][0]],
    ]
    return [sum(inv[p][q] * b[q] for q in range(3)) / det for p in range(3)]
