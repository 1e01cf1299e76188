# The paper's basic experiment: an area of about 2.5 x 1.6 m of free floor,
# closed by shelves and walls, with a kitchen (microwave oven on a counter,
# kitchen table, refrigerator) at one end and a desk with two chairs at the
# other; the robot starts in the middle. The room is 4.0 x 2.8 m wall to
# wall; the shelves along the long walls and the furniture at both ends leave
# about 2.9 x 2.2 m of floor, room for the 0.3 m robot to turn and drive.
# World frame: origin at the room's centre, x toward the kitchen (the start
# heading), y to the north.
# Each target stands 0.45-0.6 m in front of what it names, in free floor, and
# nothing stands between it and the start: a reflex controller that heads for
# the named thing and stops 0.7 m before an obstacle ends within 0.5 m.
name: basic
room: [[-2.0, -1.4], [2.0, -1.4], [2.0, 1.4], [-2.0, 1.4]]
wall_height_m: 2.4
objects:
  # shelves along the north and south walls
  - {label: bookcase, center: [-0.9, 1.25], size: [1.2, 0.3, 1.8], color: [118, 80, 48]}
  - {label: bookcase, center: [0.2, -1.25], size: [1.4, 0.3, 1.5], color: [96, 66, 42]}
  # the desk against the west wall, a chair at each end of it
  - {label: desk, center: [-1.7, -0.2], size: [0.6, 1.2, 0.74], color: [150, 108, 68]}
  - {label: chair, center: [-1.75, 0.7], size: [0.45, 0.45, 0.9], color: [40, 72, 142]}
  - {label: chair, center: [-1.75, -1.1], size: [0.45, 0.45, 0.9], color: [40, 72, 142]}
  # the kitchen at the east end: a table and the refrigerator in the north-east corner,
  # the microwave oven on a 0.9 m counter against the east wall
  - {label: kitchen_table, center: [1.0, 1.1], size: [0.7, 0.5, 0.72], color: [196, 156, 102]}
  - {label: refrigerator, center: [1.7, 1.1], size: [0.55, 0.55, 1.75], color: [232, 232, 226]}
  - {label: microwave_oven, center: [1.78, -0.3], size: [0.4, 0.55, 0.32], elevation: 0.9, color: [44, 44, 50]}
regions:
  - {name: kitchen, polygon: [[0.6, -1.05], [2.0, -1.05], [2.0, 1.4], [0.6, 1.4]], color: [216, 202, 160]}
robot: {x: 0.0, y: 0.0, yaw: 0.0, radius: 0.3, camera_height_m: 1.2}
tasks:
  - {instruction: "Go to the kitchen", target: [1.05, 0.3], success_radius: 0.5}
  - {instruction: "Look at the microwave oven", target: [1.03, -0.3], success_radius: 0.5}
  - {instruction: "Go to the desk", target: [-0.85, -0.2], success_radius: 0.5}
