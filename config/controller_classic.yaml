# Controller mode 'classic' (ulel_control/st_smc.py).
/**:
  ros__parameters:
    controller:
      mode: classic
      profile: classic
