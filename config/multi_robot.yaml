# Three tracked robots against one host (read by every node: the /** wildcard). The host's
# anchors are the paper's regular tetrahedron of 2.5 m edges, as in config/layout.yaml; each
# robot carries the paper's 2.5 m tag triangle in its own frame. Tag ids must be unique over
# all robots: the ranges of every robot share the one uwb/ranges topic and are routed by tag.
# Each robot's topics are the single-robot ones under its name: robot1/uwb/pose, ...
/**:
  ros__parameters:
    anchor_ids: [a0, a1, a2, a3]
    anchor_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0, 0.0, 0.0, 2.041241]
    robots: [robot1, robot2, robot3]
    robot1:
      tag_ids: [r1t0, r1t1, r1t2]
      tag_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0]
      tracked_frame: robot1
    robot2:
      tag_ids: [r2t0, r2t1, r2t2]
      tag_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0]
      tracked_frame: robot2
    robot3:
      tag_ids: [r3t0, r3t1, r3t2]
      tag_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0]
      tracked_frame: robot3
