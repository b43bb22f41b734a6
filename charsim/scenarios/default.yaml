# The shipped default scenario: the 2-lane roundabout at moderate traffic.
name: default
sim:
  step_length: 0.1   # [s]
  steps: 1200        # [steps] = 120 s
  seed: 0
demand:
  density: 400       # [veh/h per entry]
  controlled_share: 0.3
control:
  controller: sumo
