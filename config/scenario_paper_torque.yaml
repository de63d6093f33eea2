# Scenario 'paper_torque' (ulel_sim/scenarios.py documents it).
reference_generator:
  ros__parameters:
    scenario:
      name: paper_torque
