# The lab's mock-up kitchen, where the demonstrations are recorded: the seen dishes.
kitchen: lab
dishes:
  - name: bowl
    dish: blue_bowl
    xyz: [0.22, -0.45]
    rpy_deg: [0, 0, 0]
lever_angle: 0.0
cameras:
  count: 8
  width: 640
  height: 480
  fps: 30
noise: realistic
random_seed: 0
