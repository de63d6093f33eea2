# Controller mode 'adaptive' (ulel_control/st_smc.py).
/**:
  ros__parameters:
    controller:
      mode: adaptive
