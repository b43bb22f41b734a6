# Same as default but over a TraCI socket (for sumo-gui or co-simulating clients).
name: traci
sim:
  backend: traci
  steps: 600
demand:
  density: 400
