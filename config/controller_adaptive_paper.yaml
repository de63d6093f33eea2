# Controller mode 'adaptive', PAPER-FAITHFUL variant (ulel_control/st_smc.py): Eq. 4 with the
# explicit 4 ms discretisation of the Simulink target and the PSO prediction of Eq. 11-12 on
# the nominal model (no disturbance), with the pre-issue-9 PSO weights of config/ulel.yaml.
# Use: ulel-batch --controller adaptive_paper (or session.sh --controller adaptive_paper);
# the same as --controller adaptive --set controller.discretization=explicit
# --set pso.prediction=nominal --set pso.gamma=1e-4.
/**:
  ros__parameters:
    controller:
      mode: adaptive
      profile: adaptive_paper
      discretization: explicit
pso_gain_server:
  ros__parameters:
    pso:
      prediction: nominal
      horizon: 0.004
      gamma: 1.0e-4
