# Default layout of the reference paper (section IV): the host's 4 anchors form a regular
# tetrahedron of 2.5 m edges (base triangle on the host deck, z = 0, apex 2.041 m above it;
# shortest altitude z_a = 2.041 m, circumradius 1.531 m) and the tracked robot's 3 tags a regular
# triangle of 2.5 m edges in its z = 0 plane (shortest altitude h_1 = 2.165 m, circumradius
# 1.443 m). Read by both nodes (the /** wildcard). Metres; host frame FG for anchors, tracked
# frame FB for tags.
/**:
  ros__parameters:
    tag_ids: [t0, t1, t2]
    tag_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0]
    anchor_ids: [a0, a1, a2, a3]
    anchor_positions: [0.0, 1.443376, 0.0, -1.25, -0.721688, 0.0, 1.25, -0.721688, 0.0, 0.0, 0.0, 2.041241]

