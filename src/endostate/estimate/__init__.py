"""State estimation: a generic UKF core (:mod:`ukf`), the endoscope state-space
model (:mod:`endoscope`), the paper's baseline (:mod:`paper`), the friendly
layer that filters a log file (:mod:`run`), the sensor calibration against a
reference force (:mod:`sensors`) and the bench camera's fit to a target of known
pose (:mod:`camera_target`)."""
