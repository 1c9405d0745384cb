"""Pure-JAX physics: no files, no command line.

- :mod:`endostate.physics.kinematics`: the link chain and the free arc (DESIGN 3.1, 3.3).
- :mod:`endostate.physics.mechanics`: cable, moment arms, redistribution, load cell (DESIGN 3.2-3.5).
- :mod:`endostate.physics.removal`: energies, chatter and removed mass (DESIGN 5).
"""
