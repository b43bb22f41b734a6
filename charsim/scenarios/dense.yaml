# Heavy traffic: the safety term binds.
name: dense
sim:
  steps: 1800        # [steps] = 180 s
demand:
  density: 900       # [veh/h per entry]
  controlled_share: 0.2
