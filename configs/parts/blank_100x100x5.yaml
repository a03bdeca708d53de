# A 100 x 100 x 5 mm blank with a 20 mm centre hole and four 8 mm corner holes.
# Part frame: origin at the centroid, z normal to the plate. The blank looks the same after a quarter
# turn about z and after a half turn about x (upside down), so those poses are equal.
name: blank_100x100x5
mesh: meshes/blank_100x100x5.stl
sampling:
  model_points: 40000
  coarse_voxel: 3 mm
  fine_voxel: 1 mm
symmetry:
  - {axis: [0, 0, 1], order: 4}
  - {axis: [1, 0, 0], order: 2}
pick_points:
  - name: top_solid
    position: 0 25 2.5 mm        # between the centre hole and the corner holes
    approach: [0, 0, -1]
    approach_distance: 40 mm
    retreat_distance: 60 mm
vacuum_cup_diameter: 16 mm
stamp:
  T_base_part: {position: 0 500 122.5 mm, rpy: 0 0 0 deg}
  tolerance: {position: 0.5 mm, angle: 0.5 deg}
acceptance:
  min_inlier_ratio: 0.8
  max_free_space_violation: 0.03  # true poses: at most 0.013 (time of flight, 100 brackets)
  max_hidden_behind: 0.03  # model surface behind what the camera saw of the part
  min_normal_agreement: 0.9  # seen surface whose normal agrees with the model's
  max_rmse: 0.5 mm
  min_fitness: 0.5
