# Subject 2: OUR CHOICE, a taller and heavier wearer than subject 1 ("different size and
# weight" in the paper).
/**:
  ros__parameters:
    subject:
      profile: subject_2
      present: true
      mass_kg: 95.0
      height_m: 1.88
