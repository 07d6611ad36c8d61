"""Simulation demonstrations (issue 4): the asset-free SetTable-like Fetch suite and the MS-HAB adapters.

  scene.py      kitchen geometry from primitives (counter + drawer, fridge + door, table, apple, bowl)
  layouts.py    the proprioceptive state layouts (pure Python: readable without ManiSkill)
  envs.py       the 7 ManiSkill3 subtask envs, MS-HAB success rules, ``make_env`` / ``observe`` / ``step_info``
  motion.py     Fetch arm IK, joint servoing, base navigation primitives
  experts.py    scripted privileged-state experts (``scripted_expert``)
  labels.py     MS-HAB event labels and keep rules
  expert_rollout.py one expert episode -> arrays, labels, ``mobilewam.types.Episode``
  trajectory.py ManiSkill .h5 / .json trajectory files (staging, merge, read)
  generate.py   generation as Ray actors (retries, resume) -> trajectories, labels.json, shards
  replay.py     re-render recorded trajectories at another camera resolution
  mshab.py      MS-HAB subtask envs, released RL checkpoints (safe loading), asset requirements
Importing this package imports nothing heavy; ManiSkill loads with ``pipeline.sim.envs``.
"""
