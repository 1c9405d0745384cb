"""Live monitoring and planning (DESIGN 9): the streaming removal estimator
(:mod:`.kernel`: pure ``monitor_init`` / ``monitor_step``; :mod:`.prep`: the
streaming log preparation), the thin object and the command (:mod:`.run`),
and the grinding planner (:mod:`.plan`)."""
