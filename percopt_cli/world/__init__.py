"""The world an experiment describes: the map, its free space, the camera's pixel geometry.

Owns: :mod:`.scene` (roads, convex obstacles and the free-space half-planes
``F_k = {r : a_i^T r <= b_i}`` built at a point), :mod:`.camera` (metres <-> pixels),
:mod:`.cells` (the road-pixel classes) and :mod:`.sampling` (the training states
``X_tr = X_eq + B[r_tr]``).

Paper: the example of Sec. 5 (the roundabout, its obstacles and waypoints, the 135
road-pixel classes).

May import: core.
"""
