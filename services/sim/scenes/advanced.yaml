# The paper's advanced experiment: a larger room with a large TV on a wooden
# table, several small PC monitors on a white desk near a bookshelf, and a
# kitchen with a microwave oven that cannot be seen from the start: it stands
# behind a partition wall (the notch in the room polygon at x = 3.6-3.7 m,
# from the south wall to y = 2.6 m, leaving a 2.4 m opening to the north).
# The three tasks run in this order within one run, as in the paper.
# World frame: origin at the south-west corner, x east, y north (metres).
name: advanced
room: [[0, 0], [3.6, 0], [3.6, 2.6], [3.7, 2.6], [3.7, 0], [6, 0], [6, 5], [0, 5]]
wall_height_m: 2.5
objects:
  # living area: the wooden table against the west wall with the large TV on it, a sofa
  - {label: table, center: [0.3, 2.0], size: [0.5, 1.4, 0.6], color: [126, 84, 48]}
  - {label: television_set, center: [0.3, 2.0], size: [0.15, 1.2, 0.7], elevation: 0.6, support: false, color: [22, 22, 28]}
  - {label: sofa, center: [1.8, 0.45], size: [1.8, 0.8, 0.8], color: [92, 106, 80]}
  # office corner: the white desk with three monitors, bookshelves beside it
  - {label: desk, center: [1.6, 4.65], size: [1.6, 0.7, 0.74], color: [238, 238, 232]}
  - {label: monitor_(computer_equipment), center: [1.1, 4.8], size: [0.45, 0.15, 0.35], elevation: 0.74, support: false, color: [18, 18, 22]}
  - {label: monitor_(computer_equipment), center: [1.6, 4.8], size: [0.45, 0.15, 0.35], elevation: 0.74, support: false, color: [18, 18, 22]}
  - {label: monitor_(computer_equipment), center: [2.1, 4.8], size: [0.45, 0.15, 0.35], elevation: 0.74, support: false, color: [18, 18, 22]}
  - {label: bookcase, center: [3.0, 4.8], size: [1.0, 0.4, 1.9], color: [118, 80, 48]}
  - {label: bookcase, center: [0.2, 3.9], size: [0.4, 1.0, 1.9], color: [118, 80, 48]}
  # kitchen, behind the partition: microwave oven on a counter, refrigerator, kitchen table
  - {label: microwave_oven, center: [4.7, 0.25], size: [0.55, 0.4, 0.32], elevation: 0.9, color: [44, 44, 50]}
  - {label: refrigerator, center: [5.65, 0.35], size: [0.6, 0.6, 1.8], color: [232, 232, 226]}
  - {label: kitchen_table, center: [5.65, 1.8], size: [0.7, 1.0, 0.75], color: [196, 156, 102]}
regions:
  - {name: kitchen, polygon: [[3.7, 0], [6, 0], [6, 2.6], [3.7, 2.6]], color: [216, 202, 160]}
  - {name: living room, polygon: [[0.6, 0.9], [2.8, 0.9], [2.8, 3.3], [0.6, 3.3]], color: [150, 112, 108]}
robot: {x: 2.2, y: 3.0, yaw: 0.0, radius: 0.3, camera_height_m: 1.2}
sequence: true   # one run gives the three instructions in turn, each from where the last one ended
tasks:
  - {instruction: "Look at the large TV display on the wooden table", target: [1.15, 2.0], success_radius: 0.5}
  - {instruction: "Look at the multiple small PC monitors on the white desk near the bookshelf", target: [1.6, 3.65], success_radius: 0.5}
  - {instruction: "Check the microwave oven", target: [4.7, 1.1], success_radius: 0.5}
