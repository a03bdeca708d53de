# An L-bracket: 80 x 50 x 5 mm base with two 8 mm holes, a 6 mm flange 40 mm high with a 10 mm hole.
# Part frame: origin at the centre of the base's underside, x along the base away from the flange.
name: l_bracket_80x50x40
mesh: meshes/l_bracket_80x50x40.stl
sampling:
  model_points: 40000
  coarse_voxel: 3 mm
  fine_voxel: 1 mm
pick_points:
  - name: base_top
    position: 22 0 5 mm
    approach: [0, 0, -1]
    approach_distance: 40 mm
    retreat_distance: 70 mm
vacuum_cup_diameter: 16 mm
stamp:
  T_base_part: {position: 0 500 120 mm, rpy: 0 0 0 deg}
  tolerance: {position: 0.5 mm, angle: 0.5 deg}
acceptance:
  min_inlier_ratio: 0.8
  max_free_space_violation: 0.03  # true poses: at most 0.013 (time of flight, 100 brackets)
  max_hidden_behind: 0.03  # model surface behind what the camera saw of the part
  min_normal_agreement: 0.9  # seen surface whose normal agrees with the model's
  max_rmse: 0.5 mm
  min_fitness: 0.5
