# Subject 1: OUR CHOICE of body mass and height (the paper's Table V is an image); a
# median adult male. Segments from Winter (2009), ulel_sim/wearer.py.
/**:
  ros__parameters:
    subject:
      profile: subject_1
      present: true
      mass_kg: 70.0
      height_m: 1.75
