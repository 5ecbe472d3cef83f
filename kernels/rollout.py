"""Batched differential-drive rollouts on rasterised scenes (one thread = one rollout, all steps fused).

Model, per substep of length ``h`` [s], SI units throughout:

1. Command: the ``(v, omega)`` issued ``actuation_delay`` [s] earlier, smoothly clamped to the speed and yaw-rate
   limits, gives wheel-speed targets ``w* = (v -+ omega b / 2) / r`` [rad/s] (left, right).
2. Reference: each wheel's servo reference slews towards its target at most ``max_accel / r`` [rad/s^2].
3. Motor: a proportional speed servo ``tau = K (w_ref - w)``, smoothly clamped to the DC-motor envelope
   (``tau_max (1 - |r w| / v_no_load)`` when driving, ``tau_max`` when braking).
4. Wheel and tyre: the wheels are massless, so at every instant the motor torque plus the rolling-resistance torque
   ``-C_rr N r sgn(w)`` (smoothed) balances the tyre's reaction ``r f_x``. The tyre force follows a regularised
   Coulomb friction circle on the slip velocity ``s = (r w - u_long_wheel, -u_lat)``:
   ``f = mu N s / sqrt(|s|^2 + v_slip^2)``, bounded by friction times normal load ``N = m g / 2``. The balance is
   solved for ``f_x`` in ``(-mu N, mu N)`` by bracketed Newton iterations: the wheel sticks when the motor is
   weaker than friction and spins (or locks) when it is stronger.
5. Body: velocities ``q = (u_long, u_lat, omega)``, taken in the frame of the heading the substep ends in, advance
   linearly-implicitly in ``(u_long, omega)``, ``(M + h sum A^T D A) dq = h G`` with ``D`` each wheel's
   quasi-static longitudinal force stiffness, so stiff tyres are stable; the lateral velocity, which decouples,
   takes a backward-Euler friction step solved exactly (it can stop a slide, never reverse it, for any friction).
   Pose follows with symplectic Euler.
6. Obstacles: a footprint disc that penetrates (signed distance below the footprint radius) is pushed back along
   the distance gradient and loses its inward normal velocity (inelastic, frictionless wall). A substep moves the
   centre less than the footprint radius (checked by the caller), so thin walls cannot be tunnelled.

Energy per substep [J]. With the forces actually applied in the step, ``f_used = f - D A dq`` (so that
``M dq = h sum A^T f_used``), the kinetic energy change is ``h sum f_used . u_mid`` exactly. It splits into
actuator work ``h sum tau_m w`` (``tau_m = r f_used_x - tau_roll`` is the torque the massless wheel transmits),
rolling dissipation ``-h sum tau_roll w``, slip dissipation ``h sum f_used . s_mid`` and contact dissipation, so
``dKE = W_act - D_slip - D_roll - D_contact`` to round-off.

Layouts (declared in ``kernels.layout``): ``state[STATE_DIM]`` = ``STATE_FIELDS`` with world-frame velocity
``(vx, vy)`` [m/s] and the wheel speeds of the last substep; ``params[PARAM_DIM]`` = ``PARAM_FIELDS``, read through
the ``P_*`` constants; ground fields per cell ``GROUND_FIELDS`` = ``(sdf [m], mu, C_rr)``; worlds packed as
``layout.Grids``.
"""

import warp as wp

from .layout import G_FRICTION, G_ROLLING, G_SDF, PARAM_DIM, STATE_DIM, Grids, GroundSample, param_index  # noqa: F401

P_MASS = param_index("mass")
P_INERTIA = param_index("yaw_inertia")
P_WHEEL_BASE = param_index("wheel_base")
P_WHEEL_RADIUS = param_index("wheel_radius")
P_FOOTPRINT = param_index("footprint_radius")
P_MAX_SPEED = param_index("max_speed")
P_MAX_YAW_RATE = param_index("max_yaw_rate")
P_MAX_ACCEL = param_index("max_accel")
P_MAX_TORQUE = param_index("max_wheel_torque")
P_NO_LOAD_SPEED = param_index("motor_no_load_speed")
P_SERVO_GAIN = param_index("servo_gain")
P_DELAY = param_index("actuation_delay")
P_FRICTION_SCALE = param_index("friction_scale")
P_ROLLING_SCALE = param_index("rolling_scale")
NEWTON_ITERATIONS = wp.constant(6)  # bracketed Newton iterations of each wheel's torque balance
LATERAL_ITERATIONS = wp.constant(6)  # bracketed Newton iterations of the implicit lateral friction step
MIN_FRICTION_FORCE = wp.constant(1.0e-3)  # [N] keeps the friction circle defined on frictionless ground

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
    y = x  # the identity band returns x itself, so the derivative is 1 at x = 0 too
    if a >= limit + d:
        y = wp.sign(x) * limit
    elif a > limit - d:
        e = a - (limit - d)
        y = wp.sign(x) * (a - e * e / (4.0 * d))
    return y


@wp.func
def smooth_clamp_grad(x: float, limit: float, sharpness: float):
    """Partial derivatives of smooth_clamp with respect to ``x`` and to ``limit``."""
    d = limit / sharpness
    a = wp.abs(x)
    dx = float(1.0)
    dlimit = float(0.0)
    if a >= limit + d:
        dx = 0.0
        dlimit = 1.0
    elif a > limit - d:
        e = a - (limit - d)
        dx = 1.0 - e / (2.0 * d)
        dlimit = wp.sign(x) * (e * (1.0 - 1.0 / sharpness) / (2.0 * d) + e * e / (4.0 * d * limit))
    return dx, dlimit


@wp.func
def smooth_positive(z: float, d: float):
    """C1 ``max(z, 0)``: quadratic blend over ``[-d, d]``; returns the value and its slope."""
    y = z
    slope = float(1.0)
    if z <= -d:
        y = 0.0
        slope = 0.0
    elif z < d:
        y = (z + d) * (z + d) / (4.0 * d)
        slope = (z + d) / (2.0 * d)
    return y, slope


@wp.func
def ground_sample(ground: wp.array[GroundSample], offset: int, nx: int, ny: int, origin: wp.vec2, res: float,
                  p: wp.vec2):
    """Bilinear sample of one world's ground fields (``GROUND_FIELDS``; the world's cells start at ``offset``
    in ``ground``, ``nx x ny`` cells of ``res`` [m] from ``origin``) at point ``p`` [m], clamped to the border,
    and the gradient of the signed distance [-]."""
    fx = wp.clamp((p[0] - origin[0]) / res - 0.5, 0.0, float(nx - 1))
    fy = wp.clamp((p[1] - origin[1]) / res - 0.5, 0.0, float(ny - 1))
    x0 = wp.min(int(wp.floor(fx)), wp.max(nx - 2, 0))
    y0 = wp.min(int(wp.floor(fy)), wp.max(ny - 2, 0))
    x1 = wp.min(x0 + 1, nx - 1)
    y1 = wp.min(y0 + 1, ny - 1)
    tx = fx - float(x0)
    ty = fy - float(y0)
    f00 = ground[offset + y0 * nx + x0]
    f10 = ground[offset + y0 * nx + x1]
    f01 = ground[offset + y1 * nx + x0]
    f11 = ground[offset + y1 * nx + x1]
    value = (f00 * (1.0 - tx) + f10 * tx) * (1.0 - ty) + (f01 * (1.0 - tx) + f11 * tx) * ty
    dsdx = ((f10[G_SDF] - f00[G_SDF]) * (1.0 - ty) + (f11[G_SDF] - f01[G_SDF]) * ty) / res
    dsdy = ((f01[G_SDF] - f00[G_SDF]) * (1.0 - tx) + (f11[G_SDF] - f10[G_SDF]) * tx) / res
    return value, wp.vec2(dsdx, dsdy)


@wp.func
def contact_velocity(q: wp.vec3, sigma_hb: float):
    """(longitudinal, lateral) velocity [m/s] of the wheel whose rolling speed is ``u_long + sigma_hb * omega``
    (``sigma_hb = -b/2`` for the left wheel, ``+b/2`` for the right): ``A q`` with ``A = [[1, 0, sigma_hb],
    [0, 1, 0]]``."""
    return wp.vec2(q[0] + sigma_hb * q[2], q[1])


@wp.func
def body_force(f: wp.vec2, sigma_hb: float):
    """``A^T f``: the generalised force on ``(u_long, u_lat, omega)`` of a wheel force ``f`` [N]."""
    return wp.vec3(f[0], f[1], sigma_hb * f[0])


@wp.func
def motor_torque(w: float, w_ref: float, r: float, gain: float, stall: float, no_load: float, sharpness: float):
    """Servo torque [N m] of one motor at wheel speed ``w`` [rad/s] tracking ``w_ref``, within the DC-motor
    envelope, and its derivative d tau / d w."""
    raw = gain * (w_ref - w)
    limit = stall
    dlimit_dw = float(0.0)
    if raw * w > 0.0:  # driving in the direction of motion: back-EMF reduces the available torque
        z = 1.0 - wp.abs(r * w) / no_load
        y, slope = smooth_positive(z, 1.0 / sharpness)
        limit = stall * (y + 1.0e-3)
        dlimit_dw = -stall * slope * r * wp.sign(w) / no_load
    dx, dlimit = smooth_clamp_grad(raw, limit, sharpness)
    return smooth_clamp(raw, limit, sharpness), -gain * dx + dlimit * dlimit_dw


@wp.func
def rolling_torque(w: float, r: float, c: float, v_roll: float):
    """Rolling-resistance torque [N m] on a wheel spinning at ``w`` [rad/s] with ``c = C_rr N`` [N], and d/dw;
    the sign of the rolling speed ``u = r w`` is smoothed as ``u / sqrt(u^2 + v_roll^2)``."""
    u = r * w
    rho = wp.sqrt(u * u + v_roll * v_roll)
    return -c * r * u / rho, -c * r * r * v_roll * v_roll / (rho * rho * rho)


@wp.func
def balance_residual(f: float, u_x: float, big_s: float, big_f: float, w_ref: float, r: float, gain: float,
                     stall: float, no_load: float, c_roll: float, v_roll: float, sharpness: float):
    """Torque balance ``chi = r f - tau_motor(w) - tau_roll(w)`` [N m] of a massless wheel whose tyre carries the
    longitudinal force ``f`` [N] (the wheel speed ``w`` follows from inverting the friction circle), its slope
    d chi / d f, the rolling torque and the torque stiffness ``g = -d(tau_motor + tau_roll)/dw``."""
    inv_den = 1.0 / wp.sqrt(big_f * big_f - f * f)
    w = (u_x + big_s * f * inv_den) / r
    tm, dtm = motor_torque(w, w_ref, r, gain, stall, no_load, sharpness)
    tr, dtr = rolling_torque(w, r, c_roll, v_roll)
    g = -(dtm + dtr)
    return r * f - tm - tr, r + g * big_s * big_f * big_f * inv_den * inv_den * inv_den / r, tr, g


@wp.func
def bracketed_newton(f: float, lo: float, hi: float, chi: float, dchi: float):
    """One Newton step on the increasing function ``chi(f)``, kept inside its shrinking bracket ``[lo, hi]``."""
    if chi > 0.0:
        hi = f
    else:
        lo = f
    step = f - chi / dchi
    if step < lo or step > hi:  # (a converged step may land on the bracket itself)
        step = 0.5 * (lo + hi)
    return step, lo, hi


@wp.func
def warm_start(u: wp.vec2, w_guess: float, r: float, big_f: float, big_s: float):
    """The tyre force the last wheel speed would give at the new contact velocity."""
    s0 = r * w_guess - u[0]
    return big_f * s0 / wp.sqrt(s0 * s0 + big_s * big_s)


@wp.func
def wheel_solution(f: float, u: wp.vec2, big_f: float, big_s: float, r: float, g: float):
    """At the solved longitudinal force ``f``: the tyre force ``(f, f_y)`` [N] at the start of the substep, the
    wheel speed [rad/s], the longitudinal force stiffness [N s/m], ``c2 = s_x^2 + v_slip^2`` [m^2/s^2] (what the
    lateral friction law sees of the longitudinal slip) and ``dw_du`` [rad/m], how the balanced wheel speed follows
    the contact's rolling speed."""
    den = wp.sqrt(big_f * big_f - f * f)
    s_x = big_s * f / den
    ds_df = big_s * big_f * big_f / (den * den * den)
    rho = big_s * big_f / den  # |(s_x, s_y, v_slip)|
    k_x = g / (r * r + g * ds_df)
    c2 = rho * rho - u[1] * u[1]
    return wp.vec2(f, -big_f * u[1] / rho), (u[0] + s_x) / r, k_x, c2, r / (r * r + g * ds_df)


@wp.func
def lateral_force(u: float, big_f: float, c2: float):
    """Lateral tyre force [N] at lateral velocity ``u`` [m/s] on the friction circle of bound ``big_f`` [N], with
    the longitudinal slip held at ``c2 = s_x^2 + v_slip^2``, and its slope d f / d u (< 0)."""
    rho = wp.sqrt(u * u + c2)
    return -big_f * u / rho, -big_f * c2 / (rho * rho * rho)


@wp.func
def lateral_step(u0: float, m: float, h: float, big_f: float, c2_l: float, c2_r: float):
    """Backward-Euler lateral velocity [m/s] after a substep: the root of
    ``g(u) = m (u - u0) - h (f_l(u) + f_r(u))``, with both tyres' forces evaluated at the end of the step.

    ``g`` increases strictly and changes sign on ``[0, u0]``, so the root lies between zero and ``u0``: lateral
    friction can stop a slide but never reverse it, for any friction and step (an explicit friction step reverses
    the slide and oscillates once ``h mu g`` exceeds a few ``v_slip``). The secant start ``u0 / (1 + h sum F / (m
    rho))`` already lies in the bracket; bracketed Newton iterations refine it, and as in the wheel balance the last
    step is taken from a converged point, so gradients are those of the root. Returns ``u1`` and the two forces.
    """
    rho_l = wp.sqrt(u0 * u0 + c2_l)
    rho_r = wp.sqrt(u0 * u0 + c2_r)
    u = u0 / (1.0 + h * big_f * (1.0 / rho_l + 1.0 / rho_r) / m)
    lo = wp.min(u0, 0.0)
    hi = wp.max(u0, 0.0)
    tol = 1.0e-6 * m * (wp.abs(u0) + 1.0e-3)
    done = int(0)
    for _it in range(LATERAL_ITERATIONS):
        if done == 0:
            f_l, df_l = lateral_force(u, big_f, c2_l)
            f_r, df_r = lateral_force(u, big_f, c2_r)
            chi = m * (u - u0) - h * (f_l + f_r)
            dchi = m - h * (df_l + df_r)
            u, lo, hi = bracketed_newton(u, lo, hi, chi, dchi)
            if wp.abs(chi) < tol:
                done = 1
    f_l, _dl = lateral_force(u, big_f, c2_l)
    f_r, _dr = lateral_force(u, big_f, c2_r)
    return u, f_l, f_r


@wp.func
def wheel_pair_balance(u_l: wp.vec2, u_r: wp.vec2, ref_l: float, ref_r: float, w_l: float, w_r: float, r: float,
                       gain: float, stall: float, no_load: float, c_roll: float, fmax: float, v_slip: float,
                       v_roll: float, sharpness: float):
    """Quasi-static wheels: for each wheel at contact velocity ``u`` [m/s] solve
    ``r f_x = tau_motor(w) + tau_roll(w)`` for the tyre force, where the slip ``r w - u_x`` follows from ``f_x`` by
    inverting the friction circle of bound ``F = mu N``.

    The balance is monotone in ``f_x`` on ``(-F, F)``, so a bisection bracket keeps the Newton iterations safe.
    A wheel stops after the step taken from a point whose residual is below 1e-4 of ``r F``; that last step is a
    Newton step from a converged point, whose derivative is that of the root (implicit function theorem), so
    gradients through the solve are right. From the warm start (the last substep's wheel speed) this takes two
    evaluations on average; measured in float64 on random rollouts, the largest residual left is 6e-5 of ``r F``
    (99.9% of substeps below 7e-6). The two wheels iterate in step so that their independent work overlaps.

    Returns, for the left then the right wheel: tyre force, wheel speed, rolling torque, longitudinal stiffness,
    ``c2`` (see :func:`wheel_solution`), ``dw_du``.
    """
    big_f = wp.max(fmax, MIN_FRICTION_FORCE)
    tol = 1.0e-4 * r * big_f
    # slip scale across the rolling direction (both wheels sit on the axle, so they share the lateral velocity)
    s_l = wp.sqrt(u_l[1] * u_l[1] + v_slip * v_slip)
    s_r = s_l
    f_l = warm_start(u_l, w_l, r, big_f, s_l)
    f_r = warm_start(u_r, w_r, r, big_f, s_r)
    lo_l = -big_f
    hi_l = big_f
    lo_r = -big_f
    hi_r = big_f
    done_l = int(0)
    done_r = int(0)
    tr_l = float(0.0)
    tr_r = float(0.0)
    g_l = float(0.0)
    g_r = float(0.0)
    for _it in range(NEWTON_ITERATIONS):
        if done_l == 0:
            chi, dchi, tr_l, g_l = balance_residual(f_l, u_l[0], s_l, big_f, ref_l, r, gain, stall, no_load, c_roll,
                                                    v_roll, sharpness)
            f_l, lo_l, hi_l = bracketed_newton(f_l, lo_l, hi_l, chi, dchi)
            if wp.abs(chi) < tol:
                done_l = 1
        if done_r == 0:
            chi, dchi, tr_r, g_r = balance_residual(f_r, u_r[0], s_r, big_f, ref_r, r, gain, stall, no_load, c_roll,
                                                    v_roll, sharpness)
            f_r, lo_r, hi_r = bracketed_newton(f_r, lo_r, hi_r, chi, dchi)
            if wp.abs(chi) < tol:
                done_r = 1
    # tr and g come from the last iterate: converged, so the same as at the solution
    force_l, wl, k_l, c2_l, dw_l = wheel_solution(f_l, u_l, big_f, s_l, r, g_l)
    force_r, wr, k_r, c2_r, dw_r = wheel_solution(f_r, u_r, big_f, s_r, r, g_r)
    return force_l, wl, tr_l, k_l, c2_l, dw_l, force_r, wr, tr_r, k_r, c2_r, dw_r


@wp.kernel
def rollout(
    settings: SimSettings,
    world: wp.array[int],
    grids: Grids,
    ground: wp.array[GroundSample],
    params: wp.array2d[float],
    commands: wp.array2d[wp.vec2],
    prev_commands: wp.array2d[wp.vec2],
    state0: wp.array2d[float],
    first: int,
    states: wp.array3d[float],
    energy: wp.array3d[float],
    contact: wp.array2d[float],
):
    """Roll out rollout ``first + tid`` for ``steps * substeps`` substeps.

    Inputs: ``commands[B, T]`` (v [m/s], omega [rad/s]) per control step, ``prev_commands[B, H]`` (the commands
    of the H control steps before t = 0, oldest first, so that a delay of up to ``H dt`` reads real history),
    ``state0[B, 10]``, ``params[B, P]``. Outputs: ``states[B, T*S+1, 10]``, ``energy[B, T*S, 4]`` (actuator
    work, slip, rolling and contact dissipation [J] per substep), ``contact[B, T*S]`` (1 where the footprint touched
    an obstacle). Each substep writes its own slots, which is what lets Warp differentiate the time loop.
    """
    b = wp.tid() + first
    w = world[b]
    # the world's grid, read once per rollout
    origin = grids.origin[w]
    res = grids.resolution[w]
    nx = grids.nx[w]
    ny = grids.ny[w]
    off = grids.offset[w]

    m = params[b, P_MASS]
    inertia = params[b, P_INERTIA]
    base = params[b, P_WHEEL_BASE]
    r = params[b, P_WHEEL_RADIUS]
    footprint = params[b, P_FOOTPRINT]
    gain = params[b, P_SERVO_GAIN]
    stall = params[b, P_MAX_TORQUE]
    no_load = params[b, P_NO_LOAD_SPEED]
    delay = params[b, P_DELAY]
    sharp = settings.clamp_sharpness
    h = settings.dt / float(settings.substeps)
    max_dref = params[b, P_MAX_ACCEL] * h / r
    normal = 0.5 * m * settings.gravity  # per drive wheel [N]
    n_sub = settings.steps * settings.substeps
    # read before the time loop: Warp 1.19's adjoint of an array's ``.shape`` resets the adjoint array's shape,
    # which inside the loop would make every later (reverse-order) bounds check of that adjoint fail in debug mode
    history = prev_commands.shape[1]
    # the left wheel sits at +b/2 (rolling speed u_long - b/2 omega), the right one at -b/2
    hb_l = -0.5 * base
    hb_r = 0.5 * base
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
        # both indices stay in bounds whichever branch is taken: the adjoint of a load adds into its slot, so
        # an out-of-range read here would be an out-of-range write in the backward pass
        cmd = commands[b, wp.clamp(ci, 0, settings.steps - 1)]
        if ci < 0:
            cmd = prev_commands[b, wp.max(history + ci, 0)]
        v_c = smooth_clamp(cmd[0], params[b, P_MAX_SPEED], sharp)
        w_c = smooth_clamp(cmd[1], params[b, P_MAX_YAW_RATE], sharp)
        ref_l1 = ref_l + smooth_clamp((v_c - 0.5 * base * w_c) / r - ref_l, max_dref, sharp)
        ref_r1 = ref_r + smooth_clamp((v_c + 0.5 * base * w_c) / r - ref_r, max_dref, sharp)

        # 3-4. ground, then each quasi-static wheel's tyre force at the start of the substep
        g, _grad = ground_sample(ground, off, nx, ny, origin, res, wp.vec2(x, y))
        fmax = wp.max(g[G_FRICTION], 0.0) * params[b, P_FRICTION_SCALE] * normal
        c_roll = wp.max(g[G_ROLLING], 0.0) * params[b, P_ROLLING_SCALE] * normal
        # the tyres act in the frame of the heading the substep ends in (explicit in omega), so the stored
        # velocity's lateral component is the slip the tyres left, not the frame's rotation over the substep
        c = wp.cos(psi + h * om)
        s = wp.sin(psi + h * om)
        q = wp.vec3(c * vx + s * vy, -s * vx + c * vy, om)  # (u_long, u_lat, omega)
        f_l, w_l, tr_l, k_l, c2_l, dw_l, f_r, w_r, tr_r, k_r, c2_r, dw_r = wheel_pair_balance(
            contact_velocity(q, hb_l), contact_velocity(q, hb_r), ref_l1, ref_r1, wl, wr, r, gain, stall, no_load,
            c_roll, fmax, settings.slip_velocity, settings.rolling_velocity, sharp)

        # 5. linearly implicit body step in (u_long, omega): (M + h sum A^T k A) dq = h sum A^T f; the lateral row
        # decouples and takes the backward-Euler friction step (sign-preserving for any friction)
        rhs = (body_force(f_l, hb_l) + body_force(f_r, hb_r)) * h
        k00 = m + h * (k_l + k_r)
        k02 = h * (hb_l * k_l + hb_r * k_r)
        k22 = inertia + h * (hb_l * hb_l * k_l + hb_r * hb_r * k_r)
        det = k00 * k22 - k02 * k02
        u_lat1, fy_l, fy_r = lateral_step(q[1], m, h, wp.max(fmax, MIN_FRICTION_FORCE), c2_l, c2_r)
        dq = wp.vec3((k22 * rhs[0] - k02 * rhs[2]) / det, u_lat1 - q[1], (k00 * rhs[2] - k02 * rhs[0]) / det)
        q1 = q + dq

        # wheel speeds follow the contact speeds through the step (linearised balance)
        wl1 = w_l + dw_l * contact_velocity(dq, hb_l)[0]
        wr1 = w_r + dw_r * contact_velocity(dq, hb_r)[0]
        wml = 0.5 * (w_l + wl1)
        wmr = 0.5 * (w_r + wr1)

        # energy flows of the forces actually applied during the substep, at mid-step speeds
        fu_l = wp.vec2(f_l[0] - k_l * contact_velocity(dq, hb_l)[0], fy_l)
        fu_r = wp.vec2(f_r[0] - k_r * contact_velocity(dq, hb_r)[0], fy_r)
        qm = q + 0.5 * dq
        rolling = -h * (tr_l * wml + tr_r * wmr)
        work = h * ((r * fu_l[0] - tr_l) * wml + (r * fu_r[0] - tr_r) * wmr)
        slip = h * (wp.dot(fu_l, ex * (r * wml) - contact_velocity(qm, hb_l))
                    + wp.dot(fu_r, ex * (r * wmr) - contact_velocity(qm, hb_r)))

        # pose (symplectic Euler)
        vx1 = c * q1[0] - s * q1[1]
        vy1 = s * q1[0] + c * q1[1]
        om1 = q1[2]
        x1 = x + h * vx1
        y1 = y + h * vy1
        psi1 = psi + h * om1

        # 6. obstacle contact
        g1, grad1 = ground_sample(ground, off, nx, ny, origin, res, wp.vec2(x1, y1))
        gap = g1[G_SDF] - footprint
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
