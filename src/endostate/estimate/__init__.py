"""State estimation: a generic UKF core (:mod:`ukf`), the endoscope state-space
model (:mod:`endoscope`), the paper's baseline (:mod:`paper`), and the friendly
layer that filters a log file (:mod:`run`)."""
