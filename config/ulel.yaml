# ULEL session defaults: a ROS 2 parameter file keyed by node name.
# `/**` holds what several nodes share; each node reads the sections it declares
# (ulel_session/config.py: NODE_SECTIONS). `ulel-batch` merges the same files.
# Values marked OUR CHOICE are not given by the paper (its Table IV is an image).
/**:
  ros__parameters:
    session:
      dt: 0.004              # s, 250 Hz as on the paper's dSpace DS1103 target
      duration: 100.0        # s; disturbance windows end at 80 s
      seed: 0
      realtime: false        # false = lockstep sim time (bit-identical to ulel-batch)
    model:                   # empty ULEL, Appendix A.2 (typos corrected in ulel_sim/model.py)
      m1: 5.5058
      m2: 5.2909
      l1: 0.2999
      x_m1: 0.1050
      y_m1: 0.0
      x_m2: 0.0945
      y_m2: -0.0500
      I1: 0.1142
      I2: 0.1221
      fv1: 10.4
      fv2: 5.2
      fd1: 3.9
      fd2: 1.6193
      g: 9.81
      v_eps: 0.01            # rad/s, dry-friction tanh regularisation: OUR CHOICE (no chatter at reversals)
    subject:
      profile: none
      present: false
      mass_kg: 70.0
      height_m: 1.75
    controller:
      mode: classic
      lambda: 5.0            # 1/s, sliding surface S = e' + lambda e: OUR CHOICE (Table IV unknown);
                             # error time constant 0.2 s once S = 0, well inside the 9-12 s periods of Eq. 16.
                             # Rule (checked): lambda * dt <= 0.5, the sampled e_{k+1} = (1 - lambda dt) e_k at
                             # most halves per sample (lambda <= 125 1/s at 250 Hz)
      torque_limit: [40.0, 20.0]   # N m, controller-side saturation: OUR CHOICE (Maxon current limits unknown)
      z_max: 200.0           # rad/s^2, anti-windup of the integral term: OUR CHOICE
      classic_gains: [6.0, 4.0, 6.0, 4.0]   # K1 = K2 = diag(6, 4): the paper's classic ST-SMC
      initial_gains: good    # good: K1 ~ U[1,5], K2 ~ U[1,3] (paper); bad: bad_gains
      bad_gains: [25.0, 20.0, 30.0, 20.0]   # the "bad K'" start: OUR CHOICE (high, chattering gains)
      nominal_subject: false # the controller's model is the empty exoskeleton; a wearer is uncertainty
      discretization: explicit      # K1 term of Eq. 4: explicit = the paper's 4 ms Euler (classic and shtessel
                                    # stay the paper's baselines); controller_adaptive.yaml (product) sets semi_implicit
      delay_samples: -1             # samples the law predicts ahead; -1 = the plant side's delay (plant_sim's
                                    # plant.command_delay_samples, the bridge's SYNC: 1); set it only for a mismatch trial
      observer_gain: 1.0            # OUR CHOICE: residual-acceleration observer of the prediction (README: the sweep)
      disturbance_estimate: observer  # observer (residual acceleration) or integral (-z; drops out of the prediction)
    gains:                   # feasible set of Appendix A.1, per joint: K2 > delta, K1^2 > 4 K2
      delta: [2.5, 1.4]      # |d'| bound of the paper scenario: 5*0.5 and 2*0.7 rad/s^3 (Eq. 15)
      margin: 0.05           # 5 % inside both inequalities: OUR CHOICE
      k1_min: [0.5, 0.5]
      k1_max: [40.0, 30.0]   # OUR CHOICE: keeps sqrt-term torque inside the limits
      k2_max: [60.0, 40.0]   # OUR CHOICE
      rate_limit: [0.2, 0.2, 0.2, 0.2]      # per 4 ms sample (50 /s): OUR CHOICE, no gain jumps reach the motors
      delay_rate_scale: 1.0  # with a command delay of d samples: rate_limit, pso.search_box and pso.v_max
                             # x (1 + 1.0 d): a disturbance grows for 1 + d samples before a reaction lands
                             # (0.2 at d = 2: K1, K2 at the limit for 20 samples, 60 s edge peak 0.53x classic)
    limits:                  # range of motion (rad), shoulder, elbow. The paper's Table III is an image we
                             # do not have: CONSERVATIVE CHOICE of ours, inside the human range of motion and
                             # well outside the paper's reference (0.21 .. 0.84 rad on both joints)
      q_min: [-0.35, 0.0]    # hard limits: beyond them plant_sim goes to its safe state
      q_max: [2.1, 2.1]
      soft_zone: 0.1         # inside a hard limit: the controller pushes no further outward than gravity hold
plant_sim:
  ros__parameters:
    plant:
      substeps: 8            # RK4 substeps of 0.5 ms inside each 4 ms sample: h * friction stiffness <= 1.4
                             # (stiffness 2700 1/s for v_eps above), where RK4's decay factor stays positive (no chatter)
      torque_limit: [40.0, 20.0]   # N m, last-line limit applied by the plant
      encoder_counts: 0      # 0 = exact position; e.g. 4096*4*100 for a 1024-line encoder and 100:1 gear
      velocity_noise_std: 0.0
      q0: []                 # empty = start on the reference at t = 0
      command_delay_samples: 0      # 0, 1 or 2: a command applies that many samples later (CANopen bridge: one SYNC)
      model_error:                  # plant off the controller's nominal model (fractions): 0 = exact model
        mass: 0.0                   # m1, m2 x (1 + mass); the README's robustness runs use +-0.2
        inertia: 0.0                # I1, I2 x (1 + inertia)
    # real time (schema defaults): rt.thread false (the executor's 250 Hz timer ticks; true: a
    # tick thread of its own), rt.priority 50 (SCHED_FIFO of the ticking thread; the middleware's
    # receive threads at 49), rt.lock_memory true (mlockall), rt.gc between (gc frozen after
    # start-up, a young collection after each tick), rt.cpus '' (any CPU), rt.rephase_late
    # 0.25 (a tick later than 1.25 periods restarts the timer's period from itself)
    # Plant-side node options (plant_sim and hardware_bridge; -p NAME:=V; ulel_sim/plant_base.py):
    #   watchdog_hold_periods: 3   a command late by <= 3 samples (12 ms) is held: measured latency p99
    #                              1.6 ms / max 4.9 ms, jitter max 21 ms, so a late sample is not a lost
    #                              controller; at the arm's bandwidth (~2 Hz) 12 ms of hold is harmless
    #   watchdog_periods: 12       loss after 12 samples (48 ms); between 3 and 12 the torque ramps linearly
    #                              to the safe torque (no step), zero (safe torque) only on loss
    #   grace_cycles: 25           first 0.1 s after bring-up: no deadline misses / watchdog trips counted
    #                              (a 45 ms first SYNC must not latch the session); bridge.grace_cycles: 25 idem
    #   bridge.overrun_periods: 12 hardware_bridge: a SYNC later than 12 periods (48 ms, the watchdog's loss
    #                              time) latches the safe state; a later one is a late cycle (the drives held
    #                              the last target meanwhile, as the watchdog holds a late command; counted
    #                              in deadline_misses). Was 3 (12 ms): any stall of the machine beyond that
    #                              (seen: 13-92 ms on this VM, minutes apart) left the session limp
    #   bridge.heartbeat_timeout: 0.1  s without a drive heartbeat (10 ms period) -> safe state: more than an
    #                              allowed overrun plus a period; a dead drive is caught sooner by its missing
    #                              TPDOs (bridge.max_missed_responses: 3 cycles); the drives wait as long for
    #                              ours (bridge.drive_consumer_timeout_ms: 100)
    #   writer_policy: go_safe     a second/unknown writer of /torque_command, /disturbance, /reference:
    #                              refused, counted, ERROR, latched safe state (refuse_only: only refused)
    #   recovery: true             re-arm beyond a joint limit: only torque back inside until inside
    #   safe_damping: 0.0          safe torque -safe_damping * q_dot (0: zero torque)
reference_generator:
  ros__parameters:
    scenario:
      name: paper
      disturbance_amplitude: [5.0, 2.0]   # Eq. 15
pso_gain_server:
  ros__parameters:
    pso:                     # every value OUR CHOICE (Table IV unknown); tuned with ulel-batch --sweep
      particles: 10          # swarm size: 10 x 10 iterations fits in well under the 4 ms sample. Rule (checked
                             # by the node at run time, and at start in real time): particles * (iterations + 1)
                             # * measured evaluation time <= 0.5 dt
      iterations: 10         # j_max
      c1: 0.6                # cognitive weight of Eq. 8
      c2: 0.8                # social weight
      c3: 8.0e-9             # Dang-Hoshino exploration term c3 r / ||V||^2: at ||V|| = v_floor a kick of
                             # 0.1 v_max (1e-6 would throw every slow particle to +v_max: r is positive)
      w_min: 0.3             # inertia of Eq. 10, decreasing from w_max to w_min
      w_max: 0.9
      v_floor: 1.0e-3        # floor of ||V|| in the c3 term
      v_max: [0.08, 0.08, 0.08, 0.08]     # velocity clamp per dimension
      search_box: [0.2, 0.2, 0.2, 0.2]  # |X| box = the gain rate limit: the swarm searches what can be applied
      stochastic_coefficients: false      # Eq. 8 as printed (no r1, r2 on c1, c2)
      include_zero: true     # particle 0 at X = 0: never worse than keeping the gains
      warm_start: true       # particle 1 at last sample's G
      alpha: 1.0             # weight of ||S(t+T)||
      beta: 1.0e-3           # weight of ||u|| (N m)
      gamma: 1.0e-4          # weight of ||X||: larger freezes the gains where a transient left them,
                             # smaller lets them drift; 1e-4 brings good and bad starts together (swept 1e-5..1e-2)
      horizon: 0.004         # T (s) of Eq. 11-12: one sample; longer horizons drive K1 down (K1* ~ sqrt|S|/T)
      smoothness: 0.0        # kappa of kappa ||u - u_k||: OUR EXTENSION, 0 = the paper's Eq. 13
      prediction: nominal    # q'' of Eq. 11-12 on the nominal model (paper); controller_adaptive.yaml (product)
                             # sets disturbance_aware (q'' - z_prev) and gamma 1e-5, with the sweeps behind them
    # rt.priority: 30 (search thread, below the controller); rt.* defaults live in the schema
    # (config.NODE_OPTIONS): a node's own key here would beat -p / session.sh --set (rcl rule)
st_smc_controller:
  ros__parameters:
    # real time (schema defaults, -p rt.priority:=N): rt.priority 45 (SCHED_FIFO of the executor
    # thread, 0: normal), rt.cpus '' (any CPU), rt.lock_memory true (mlockall), rt.gc between
    shtessel:                # Shtessel, Taleb, Plestan (Automatica 2012) adaptation: OUR CHOICE of tuning
      omega1: 20.0
      gamma1: 2.0
      mu: 0.001              # |S| boundary layer (rad/s); 0.01 lets the gains collapse to alpha_m
      alpha_m: 4.0           # lowest alpha: below it alpha grows at eta
      eta: 5.0
      epsilon: 0.5           # K2 = beta = 2 epsilon alpha
      alpha_max: 40.0        # our safety cap (the published law has none); = gains.k1_max[0]
