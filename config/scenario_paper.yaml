# Scenario 'paper' (ulel_sim/scenarios.py documents it).
reference_generator:
  ros__parameters:
    scenario:
      name: paper
