"""The ``mcff`` command line, at the top of the chain detector <- mcff_gym <- agents <- mcff."""
