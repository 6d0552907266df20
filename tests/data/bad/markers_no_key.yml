source_markers: [0, 1, 2]
target_markers: [0, 1, 2]
