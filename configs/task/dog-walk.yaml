# DMControl dog-walk, state observations; action repeat 2 and 500 agent steps per episode (tdmpc2/envs/dmcontrol.py).
defaults:
  - task_schema
name: dog-walk
