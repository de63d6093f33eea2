# Empty exoskeleton (the paper's simulations and first experiment).
/**:
  ros__parameters:
    subject:
      profile: none
      present: false
