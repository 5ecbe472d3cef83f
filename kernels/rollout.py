"""Batched differential-drive rollouts on rasterised scenes (one thread = one rollout, all steps fused).

Model, per substep of length ``h`` [s], SI units throughout:

1. Command: the ``(v, omega)`` issued ``actuation_delay`` [s] earlier, smoothly clamped to the speed and yaw-rate
   limits, gives wheel-speed targets ``w* = (v -+ omega b / 2) / r`` [rad/s] (left, right).
2. Reference: each wheel's servo reference slews towards its target at most ``max_accel / r`` [rad/s^2].
3. Motor: a proportional speed servo ``tau = K (w_ref - w)``, smoothly clamped to the DC-motor envelope
   (``tau_max (1 - |r w| / v_no_load)`` when driving, ``tau_max`` when braking), drives the wheel inertia ``J_w``.
4. Traction: the slip velocity of each wheel ``s = (r w - u_wheel, -u_lat)`` gives a regularised Coulomb friction
   circle ``f = mu N s / sqrt(|s|^2 + v_slip^2)``, bounded by friction times normal load ``N = m g / 2``.
   Rolling resistance is a torque ``-C_rr N r sgn(w)`` (smoothed) on each wheel.
5. Integration: body velocities ``(u_long, u_lat, omega)`` and wheel speeds advance linearly-implicitly,
   ``(M - h J) dq = h G(q)``. ``J = dG/dq`` is symmetric negative semi-definite, so the step is stable for stiff
   traction; the two wheel rows are eliminated first (Schur complement) leaving a 3x3 solve. Pose follows with
   symplectic Euler.
6. Obstacles: a footprint disc that penetrates (signed distance below the footprint radius) is pushed back along
   the distance gradient and loses its inward normal velocity (inelastic, frictionless wall). A substep moves the
   centre less than the footprint radius (checked by the caller), so thin walls cannot be tunnelled.

Energy per substep [J]: actuator work ``h sum tau w_mid``, slip dissipation ``h sum f . s_mid``, rolling and contact
dissipation. The forces actually applied are ``M dq / h``, so the change of kinetic energy (body and wheels) equals
``W_act - D_slip - D_roll - D_contact`` to round-off.

Layouts: ``state[10] = (x, y, psi, vx, vy, omega, w_left, w_right, ref_left, ref_right)`` with world-frame velocity
``(vx, vy)`` [m/s]; ``params[P]`` columns are the ``P_*`` constants; ground fields per cell are
``(sdf [m], mu, C_rr)``.
"""

import warp as wp

STATE_DIM = wp.constant(10)
PARAM_DIM = wp.constant(15)

P_MASS = wp.constant(0)  # total mass [kg]
P_INERTIA = wp.constant(1)  # yaw inertia [kg m^2]
P_WHEEL_BASE = wp.constant(2)  # [m]
P_WHEEL_RADIUS = wp.constant(3)  # [m]
P_FOOTPRINT = wp.constant(4)  # footprint radius [m]
P_MAX_SPEED = wp.constant(5)  # [m/s]
P_MAX_YAW_RATE = wp.constant(6)  # [rad/s]
P_MAX_ACCEL = wp.constant(7)  # [m/s^2]
P_MAX_TORQUE = wp.constant(8)  # stall torque per motor [N m]
P_NO_LOAD_SPEED = wp.constant(9)  # rim speed of zero driving torque [m/s]
P_SERVO_GAIN = wp.constant(10)  # [N m s/rad]
P_WHEEL_INERTIA = wp.constant(11)  # per wheel [kg m^2]
P_DELAY = wp.constant(12)  # actuation delay [s]
P_FRICTION_SCALE = wp.constant(13)  # multiplies the ground friction [-]
P_ROLLING_SCALE = wp.constant(14)  # multiplies the ground rolling resistance [-]

mat23 = wp.types.matrix(shape=(2, 3), dtype=wp.float32)


@wp.struct
class SimSettings:
    """Settings shared by all rollouts of a launch."""

    dt: float  # control period [s]
    substeps: int  # physics substeps per control period
    steps: int  # control steps T
    gravity: float  # [m/s^2]
    slip_velocity: float  # regularisation of the friction circle [m/s]
    rolling_velocity: float  # regularisation of the rolling-resistance sign [m/s]
    clamp_sharpness: float  # limit / blend half-width of the smooth clamps [-]


@wp.func
def smooth_clamp(x: float, limit: float, sharpness: float):
    """C1 clamp of ``x`` to ``[-limit, limit]``: the identity for ``|x| <= limit - d``, a quadratic blend over
    ``limit -+ d`` (``d = limit / sharpness``), constant beyond. No transcendental functions, so it is cheap."""
    d = limit / sharpness
    a = wp.abs(x)
    y = a
    if a >= limit + d:
        y = limit
    elif a > limit - d:
        e = a - (limit - d)
        y = a - e * e / (4.0 * d)
    return wp.sign(x) * y


@wp.func
def smooth_clamp_slope(x: float, limit: float, sharpness: float):
    """d smooth_clamp / d x."""
    d = limit / sharpness
    a = wp.abs(x)
    slope = float(1.0)
    if a >= limit + d:
        slope = 0.0
    elif a > limit - d:
        slope = 1.0 - (a - (limit - d)) / (2.0 * d)
    return slope


@wp.func
def smooth_positive(z: float, d: float):
    """C1 ``max(z, 0)``: quadratic blend over ``[-d, d]``."""
    y = z
    if z <= -d:
        y = 0.0
    elif z < d:
        y = (z + d) * (z + d) / (4.0 * d)
    return y


@wp.func
def ground_sample(fields: wp.array(dtype=wp.vec3), offset: int, nx: int, ny: int, origin: wp.vec2, res: float,
                  p: wp.vec2):
    """Bilinear sample of the ground fields ``(sdf, mu, C_rr)`` at world point ``p`` [m] (clamped to the border)
    and the gradient of the sdf [-]."""
    fx = wp.clamp((p[0] - origin[0]) / res - 0.5, 0.0, float(nx - 1))
    fy = wp.clamp((p[1] - origin[1]) / res - 0.5, 0.0, float(ny - 1))
    x0 = wp.min(int(wp.floor(fx)), wp.max(nx - 2, 0))
    y0 = wp.min(int(wp.floor(fy)), wp.max(ny - 2, 0))
    x1 = wp.min(x0 + 1, nx - 1)
    y1 = wp.min(y0 + 1, ny - 1)
    tx = fx - float(x0)
    ty = fy - float(y0)
    f00 = fields[offset + y0 * nx + x0]
    f10 = fields[offset + y0 * nx + x1]
    f01 = fields[offset + y1 * nx + x0]
    f11 = fields[offset + y1 * nx + x1]
    value = (f00 * (1.0 - tx) + f10 * tx) * (1.0 - ty) + (f01 * (1.0 - tx) + f11 * tx) * ty
    dsdx = ((f10[0] - f00[0]) * (1.0 - ty) + (f11[0] - f01[0]) * ty) / res
    dsdy = ((f01[0] - f00[0]) * (1.0 - tx) + (f11[0] - f10[0]) * tx) / res
    return value, wp.vec2(dsdx, dsdy)


@wp.func
def traction(s: wp.vec2, fmax: float, v_slip: float):
    """Traction force [N] of one wheel for slip velocity ``s`` [m/s], and d f / d s [N s/m]."""
    rho = wp.sqrt(wp.dot(s, s) + v_slip * v_slip)
    f = s * (fmax / rho)
    d = (wp.identity(n=2, dtype=float) - wp.outer(s, s) / (rho * rho)) * (fmax / rho)
    return f, d


@wp.func
def motor_torque(w: float, w_ref: float, r: float, gain: float, stall: float, no_load: float, sharpness: float):
    """Servo torque [N m] of one motor at wheel speed ``w`` [rad/s] tracking ``w_ref``, within the DC-motor
    envelope, and its derivative with respect to ``w`` at fixed envelope."""
    raw = gain * (w_ref - w)
    limit = stall
    if raw * w > 0.0:  # driving in the direction of motion: back-EMF reduces the available torque
        limit = stall * (smooth_positive(1.0 - wp.abs(r * w) / no_load, 1.0 / sharpness) + 1.0e-3)
    return smooth_clamp(raw, limit, sharpness), -gain * smooth_clamp_slope(raw, limit, sharpness)


@wp.func
def rolling_torque(w: float, r: float, c: float, v_roll: float):
    """Rolling-resistance torque [N m] on a wheel spinning at ``w`` [rad/s] with ``c = C_rr N`` [N], and d/dw."""
    u = r * w
    rho = wp.sqrt(u * u + v_roll * v_roll)
    return -c * r * u / rho, -c * r * r * v_roll * v_roll / (rho * rho * rho)


@wp.kernel
def rollout(
    settings: SimSettings,
    world: wp.array(dtype=int),
    grid_origin: wp.array(dtype=wp.vec2),
    grid_res: wp.array(dtype=float),
    grid_nx: wp.array(dtype=int),
    grid_ny: wp.array(dtype=int),
    grid_offset: wp.array(dtype=int),
    ground: wp.array(dtype=wp.vec3),
    params: wp.array2d(dtype=float),
    commands: wp.array2d(dtype=wp.vec2),
    prev_command: wp.array(dtype=wp.vec2),
    state0: wp.array2d(dtype=float),
    first: int,
    states: wp.array3d(dtype=float),
    energy: wp.array3d(dtype=float),
    contact: wp.array2d(dtype=float),
):
    """Roll out rollout ``first + tid`` for ``steps * substeps`` substeps.

    Inputs: ``commands[B, T]`` (v [m/s], omega [rad/s]) per control step, ``prev_command[B]`` (in force before
    t = 0), ``state0[B, 10]``, ``params[B, P]``. Outputs: ``states[B, T*S+1, 10]``, ``energy[B, T*S, 4]`` (actuator
    work, slip, rolling and contact dissipation [J] per substep), ``contact[B, T*S]`` (1 where the footprint touched
    an obstacle). Each substep writes its own slots, which is what lets Warp differentiate the time loop.
    """
    b = wp.tid() + first
    w = world[b]
    origin = grid_origin[w]
    res = grid_res[w]
    nx = grid_nx[w]
    ny = grid_ny[w]
    off = grid_offset[w]

    m = params[b, P_MASS]
    inertia = params[b, P_INERTIA]
    base = params[b, P_WHEEL_BASE]
    r = params[b, P_WHEEL_RADIUS]
    footprint = params[b, P_FOOTPRINT]
    j_w = params[b, P_WHEEL_INERTIA]
    gain = params[b, P_SERVO_GAIN]
    stall = params[b, P_MAX_TORQUE]
    no_load = params[b, P_NO_LOAD_SPEED]
    delay = params[b, P_DELAY]
    sharp = settings.clamp_sharpness
    h = settings.dt / float(settings.substeps)
    max_dref = params[b, P_MAX_ACCEL] * h / r
    normal = 0.5 * m * settings.gravity  # per drive wheel [N]
    n_sub = settings.steps * settings.substeps
    # contact-velocity maps of the left (+b/2) and right (-b/2) wheels: (u_long, u_lat) of the wheel = A q
    a_l = mat23(1.0, 0.0, -0.5 * base, 0.0, 1.0, 0.0)
    a_r = mat23(1.0, 0.0, 0.5 * base, 0.0, 1.0, 0.0)
    mass_b = wp.mat33(m, 0.0, 0.0, 0.0, m, 0.0, 0.0, 0.0, inertia)
    ex = wp.vec2(1.0, 0.0)

    for k in range(STATE_DIM):
        states[b, 0, k] = state0[b, k]

    for j in range(n_sub):
        x = states[b, j, 0]
        y = states[b, j, 1]
        psi = states[b, j, 2]
        vx = states[b, j, 3]
        vy = states[b, j, 4]
        om = states[b, j, 5]
        wl = states[b, j, 6]
        wr = states[b, j, 7]
        ref_l = states[b, j, 8]
        ref_r = states[b, j, 9]

        # 1-2. delayed, clamped command -> wheel targets -> slew-limited servo references
        ci = int(wp.floor((float(j) * h - delay) / settings.dt + 1.0e-4))
        cmd = prev_command[b]
        if ci >= 0:
            cmd = commands[b, wp.min(ci, settings.steps - 1)]
        v_c = smooth_clamp(cmd[0], params[b, P_MAX_SPEED], sharp)
        w_c = smooth_clamp(cmd[1], params[b, P_MAX_YAW_RATE], sharp)
        ref_l1 = ref_l + smooth_clamp((v_c - 0.5 * base * w_c) / r - ref_l, max_dref, sharp)
        ref_r1 = ref_r + smooth_clamp((v_c + 0.5 * base * w_c) / r - ref_r, max_dref, sharp)

        # 3-4. generalised forces at the start of the substep and their Jacobian
        g, grad_sdf = ground_sample(ground, off, nx, ny, origin, res, wp.vec2(x, y))
        fmax = wp.max(g[1], 0.0) * params[b, P_FRICTION_SCALE] * normal
        c_roll = wp.max(g[2], 0.0) * params[b, P_ROLLING_SCALE] * normal
        c = wp.cos(psi)
        s = wp.sin(psi)
        q = wp.vec3(c * vx + s * vy, -s * vx + c * vy, om)  # (u_long, u_lat, omega)
        f_l, d_l = traction(ex * (r * wl) - a_l * q, fmax, settings.slip_velocity)
        f_r, d_r = traction(ex * (r * wr) - a_r * q, fmax, settings.slip_velocity)
        tm_l, dtm_l = motor_torque(wl, ref_l1, r, gain, stall, no_load, sharp)
        tm_r, dtm_r = motor_torque(wr, ref_r1, r, gain, stall, no_load, sharp)
        tr_l, dtr_l = rolling_torque(wl, r, c_roll, settings.rolling_velocity)
        tr_r, dtr_r = rolling_torque(wr, r, c_roll, settings.rolling_velocity)
        gen_b = wp.transpose(a_l) * f_l + wp.transpose(a_r) * f_r
        gen_l = tm_l + tr_l - r * f_l[0]
        gen_r = tm_r + tr_r - r * f_r[0]

        # 5. linearly implicit step; eliminate the wheel rows, then solve the 3x3 body system
        k_bb = mass_b + (wp.transpose(a_l) * d_l * a_l + wp.transpose(a_r) * d_r * a_r) * h
        c_l = wp.transpose(a_l) * (d_l * ex) * (-h * r)
        c_r = wp.transpose(a_r) * (d_r * ex) * (-h * r)
        a_ll = j_w + h * (r * r * d_l[0, 0] - dtm_l - dtr_l)
        a_rr = j_w + h * (r * r * d_r[0, 0] - dtm_r - dtr_r)
        schur = k_bb - wp.outer(c_l, c_l) / a_ll - wp.outer(c_r, c_r) / a_rr
        rhs = gen_b * h - c_l * (h * gen_l / a_ll) - c_r * (h * gen_r / a_rr)
        dq = wp.inverse(schur) * rhs
        dwl = (h * gen_l - wp.dot(c_l, dq)) / a_ll
        dwr = (h * gen_r - wp.dot(c_r, dq)) / a_rr
        q1 = q + dq
        wl1 = wl + dwl
        wr1 = wr + dwr

        # energy flows of the forces actually applied (linearised at the end of the substep)
        fu_l = f_l + d_l * (ex * (r * dwl) - a_l * dq)
        fu_r = f_r + d_r * (ex * (r * dwr) - a_r * dq)
        qm = q + 0.5 * dq
        wml = wl + 0.5 * dwl
        wmr = wr + 0.5 * dwr
        work = h * ((tm_l + dtm_l * dwl) * wml + (tm_r + dtm_r * dwr) * wmr)
        slip = h * (wp.dot(fu_l, ex * (r * wml) - a_l * qm) + wp.dot(fu_r, ex * (r * wmr) - a_r * qm))
        rolling = -h * ((tr_l + dtr_l * dwl) * wml + (tr_r + dtr_r * dwr) * wmr)

        # pose (symplectic Euler)
        vx1 = c * q1[0] - s * q1[1]
        vy1 = s * q1[0] + c * q1[1]
        om1 = q1[2]
        x1 = x + h * vx1
        y1 = y + h * vy1
        psi1 = psi + h * om1

        # 6. obstacle contact
        g1, grad1 = ground_sample(ground, off, nx, ny, origin, res, wp.vec2(x1, y1))
        gap = g1[0] - footprint
        touched = float(0.0)
        lost = float(0.0)
        if gap < 0.0:
            touched = 1.0
            n = grad1 / wp.sqrt(wp.dot(grad1, grad1) + 1.0e-12)
            x1 = x1 - gap * n[0]
            y1 = y1 - gap * n[1]
            vn = vx1 * n[0] + vy1 * n[1]
            if vn < 0.0:
                vx1 = vx1 - vn * n[0]
                vy1 = vy1 - vn * n[1]
                lost = 0.5 * m * vn * vn

        states[b, j + 1, 0] = x1
        states[b, j + 1, 1] = y1
        states[b, j + 1, 2] = psi1
        states[b, j + 1, 3] = vx1
        states[b, j + 1, 4] = vy1
        states[b, j + 1, 5] = om1
        states[b, j + 1, 6] = wl1
        states[b, j + 1, 7] = wr1
        states[b, j + 1, 8] = ref_l1
        states[b, j + 1, 9] = ref_r1
        energy[b, j, 0] = work
        energy[b, j, 1] = slip
        energy[b, j, 2] = rolling
        energy[b, j, 3] = lost
        contact[b, j] = touched
