"""ObserveNet Control: perception, prediction, planning and control on top of ``sim_pybullet``.

The method's packages (perception, model, data, planning, control, eval) arrive with their
issues; this package exists so that the layout and imports are fixed from the start.
"""
