"""Task packages: what belongs to one benchmark, built on the generic parts of the library.

A task package holds its env, data collection, labels, ground truth and evaluation protocol.
Imports go one way: a task imports the generic packages (``envs``, ``world_models``,
``modules``, ``transforms``, ``objectives``, ``calibration``, ``data``, ``evaluation``), and
none of them imports a task.
"""
