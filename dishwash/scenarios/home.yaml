# A home kitchen: other counter, sink, faucet (a lifting lever), rack on the left.
kitchen: home
dishes:
  - name: bowl
    dish: pink_bowl
    xyz: [0.20, 0.50]
    rpy_deg: [0, 0, 30]
lever_angle: 0.03
cameras:
  count: 8
  width: 640
  height: 480
  fps: 30
noise: realistic
random_seed: 0
