# Controller mode 'shtessel' (ulel_control/st_smc.py).
/**:
  ros__parameters:
    controller:
      mode: shtessel
      profile: shtessel
