# Controller mode 'adaptive' (ulel_control/st_smc.py): the PRODUCT variant (issue 9).
# The paper-faithful variant is one file away: --controller adaptive_paper
# (config/controller_adaptive_paper.yaml). Every value below was chosen by the sweeps in the
# README's "Results on the paper scenario" (paper scenario, 100 s, seeds 0-1 then 0-4,
# good and bad starts, with command_delay_samples 0/1, subject_1/2 and +-20 % mass).
/**:
  ros__parameters:
    controller:
      mode: adaptive
      profile: adaptive
      discretization: semi_implicit   # K1 term at the S it produces: no sample-to-sample sign flip;
                                      # explicit at 4 ms chatters once K1 > ~10 (TV(u) ~ K1^2)
    gains:
      delta: [10.0, 6.0]     # K2 floor delta (1 + margin): Eq. 15 jumps at the window edges (4.2 rad/s^2 at 20 s
                             # on the shoulder), where |d'| is unbounded and the paper's 2.5/1.4 bound nothing; the
                             # integral must ramp through a jump in < 0.5 s. With 2.5/1.4 the PSO leaves K2 near the
                             # good start (its effect on S(t+T) is O(h^2)) and the 20 s peak is 0.61x classic; 6/4: 0.77x
      k1_max: [50.0, 40.0]   # semi-implicit K1 term is bounded by |S|/h whatever K1, so the 40/30 torque reason of
                             # the explicit law is gone; 40/30 leaves K1 at the bound on 1.1-1.3 % of samples, 50/40: 0.4 %
pso_gain_server:
  ros__parameters:
    pso:
      prediction: disturbance_aware   # q'' = M^-1 (u - H) - z_prev: the integral already cancels d,
                                      # so the cost no longer asks K1 to (the K1 ratchet of the paper variant)
      horizon: 0.004         # T = one sample: 5 and 6 ms drive K1 down to 4-8 (RMS e x2.5, passive shoulder
                             # error > 0.5x classic); 12 ms worse still
      gamma: 1.0e-5          # weight of ||X||: 1e-5 gives TV(u) 0.14x classic (1e-4: 0.8x, and 3.4x classic
                             # with command_delay_samples 1; 3e-5: 1.07x; 1e-3: RMS e 2x); see README
      # alpha 1, beta 1e-3 kept (ulel.yaml): beta 1e-2 or alpha 0.3 lose the shoulder (RMS e 4-10x)
