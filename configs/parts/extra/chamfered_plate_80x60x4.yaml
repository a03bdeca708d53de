# An 80 x 60 x 4 mm plate with one 10 mm corner chamfer (scripts/make_meshes.py chamfered_plate).
# Near-symmetric on purpose: a half turn about z or a flip would map the plate onto itself but for
# the chamfer, so no symmetry is declared and a flipped pose is a wrong pose.
# Part frame: origin at the bounding-box centre, z normal to the plate.
# Kept out of configs/parts/*.yaml so the default `cell bench perception` (which loads every recipe
# there) is unchanged; bench it with --recipe configs/parts/extra/chamfered_plate_80x60x4.yaml.
name: chamfered_plate_80x60x4
mesh: ../meshes/chamfered_plate_80x60x4.stl
sampling:
  model_points: 40000
  coarse_voxel: 3 mm
  fine_voxel: 1 mm
pick_points:
  - name: centre
    position: 0 0 2 mm
    approach: [0, 0, -1]
    approach_distance: 40 mm
    retreat_distance: 60 mm
vacuum_cup_diameter: 16 mm
stamp:
  T_base_part: {position: 0 500 122 mm, rpy: 0 0 0 deg}
  tolerance: {position: 0.5 mm, angle: 0.5 deg}
acceptance:
  min_inlier_ratio: 0.8
  max_free_space_violation: 0.03  # true poses: at most 0.013 (time of flight, 100 brackets)
  max_hidden_behind: 0.03  # model surface behind what the camera saw of the part
  min_normal_agreement: 0.9  # seen surface whose normal agrees with the model's
  max_rmse: 0.5 mm
  min_fitness: 0.5
