# The LangOcc vocabulary (paper appendix, Table "Vocabulary used for zero-shot semantic occupancy estimation and
# to train the Reducer"): Occ3D-nuScenes class -> text prompts, verbatim, in the paper's order.
# occ3d_index: the Occ3D-nuScenes label of the class (0 others ... 16 vegetation; 17 = free is never a prompt).
# "background" (incl. sky) maps to 0 'others', as the authors' evaluation does.
# 76 prompts in total. Loaded by langocc.vocabulary.load_vocabulary().
name: langocc-occ3d
version: 1
classes:
  - name: car
    occ3d_index: 4
    prompts: ["Vehicle designed primarily for personal use.", "car", "vehicle", "sedan", "hatch-back", "wagon",
              "van", "mini-van", "SUV", "jeep"]
  - name: truck
    occ3d_index: 10
    prompts: ["Vehicle primarily designed to haul cargo.", "pick-up", "lorry", "truck", "semi-tractor"]
  - name: trailer
    occ3d_index: 9
    prompts: ["trailer", "truck trailer", "car trailer", "bike trailer"]
  - name: bus
    occ3d_index: 3
    prompts: ["Rigid bus", "Bendy bus"]
  - name: construction_vehicle
    occ3d_index: 5
    prompts: ["Vehicle designed for construction.", "crane"]
  - name: bicycle
    occ3d_index: 2
    prompts: ["Bicycle"]
  - name: motorcycle
    occ3d_index: 6
    prompts: ["motorcycle", "vespa", "scooter"]
  - name: pedestrian
    occ3d_index: 7
    prompts: ["Adult.", "Child.", "Construction worker", "Police officer."]
  - name: traffic_cone
    occ3d_index: 8
    prompts: ["traffic cone."]
  - name: barrier
    occ3d_index: 1
    prompts: ["Temporary road barrier to redirect traffic.", "concrete barrier", "metal barrier", "water barrier"]
  - name: driveable_surface
    occ3d_index: 11
    prompts: ["Paved surface that a car can drive.", "Unpaved surface that a car can drive."]
  - name: other_flat
    occ3d_index: 12
    prompts: ["traffic island", "delimiter", "rail track", "small stairs", "lake", "river"]
  - name: sidewalk
    occ3d_index: 13
    prompts: ["sidewalk", "pedestrian walkway", "bike path"]
  - name: terrain
    occ3d_index: 14
    prompts: ["grass", "rolling hill", "soil", "sand", "gravel"]
  - name: manmade
    occ3d_index: 15
    prompts: ["man-made structure", "building", "wall", "guard rail", "fence", "pole", "drainage", "hydrant", "flag",
              "banner", "street sign", "electric circuit box", "traffic light", "parking meter", "stairs"]
  - name: vegetation
    occ3d_index: 16
    prompts: ["bushes", "bush", "plants", "plant", "potted plant", "tree", "trees"]
  - name: background
    occ3d_index: 0
    prompts: ["Any lidar return that does not correspond to a physical object, such as dust, vapor, noise, fog, raindrops, smoke and reflections.",
              "sky"]
