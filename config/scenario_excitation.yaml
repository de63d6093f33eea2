# Scenario 'excitation': the identification session (ulel-identify). A periodic Fourier
# series per joint, q_j = offset_j + ramp(t) sum_l (sin_j[l] sin(l w t) + cos_j[l] cos(l w t)),
# w = 2 pi / period, coefficients optimised by scripts/design_excitation.py for the condition
# number of the column-scaled base regressor (ulel_ident/regressor.py) inside the range of
# motion less 0.15 rad, |q'| <= 1.5 rad/s (OUR CHOICE) and 70 % of the torque limits with the
# empty exoskeleton and with subject_2 (the heaviest wearer). No disturbance. Runs under any
# controller (classic by default: --controller), in batch and in the graph.
#   condition number over one period: 2.41 (plain sinusoid of the same amplitude:
#   1.5e+03; the paper's Eq. 16 reference: 1.28e+03)
reference_generator:
  ros__parameters:
    scenario:
      name: excitation
      fourier:
        period: 10.0
        ramp_time: 5.0
        offset: [0.012539, 1.420882]
        sin_shoulder: [-0.114617, 0.092904, -0.084128, 0.025516, -0.001225]
        sin_elbow: [0.394174, 0.206738, 0.180358, 0.031504, -0.002268]
        cos_shoulder: [-0.120054, 0.042198, 0.01168, -0.044396, 0.003435]
        cos_elbow: [-0.368046, -0.177493, 0.155629, 0.136269, 0.132825]
