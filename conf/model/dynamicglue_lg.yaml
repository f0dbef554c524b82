# DynamicGlue-LG (dg_plugin/models/dynamicglue_lg.py): the authors' LightGlue layers, warm-started
# from their weights, on DynamicGlue's sparse graphs (self: kNN + shared anchors; cross: the
# k most similar keypoints, both directions) with the epipolar / time edge features entering
# through zero-initialised projections. Untrained, it is LightGlue with masked attention.
#   python train.py model=dynamicglue_lg data=street features=disk
_target_: dg_plugin.lit_module.MatcherModule
matcher: dynamicglue_lg         # zoo name (dg_plugin.registry)
matcher_conf:
  weights: disk                 # authors' LightGlue weights: disk | aliked (128-d features); null = random
  input_dim: ${data.descriptor_dim}  # must be the weights' 128: features=disk or aliked
  self_graph: knn_anchors       # knn_anchors | dense (LightGlue's self attention)
  k_self: 20                    # nearest keypoints (pixels) each keypoint attends to, besides itself
  num_anchors: 128              # shared anchors per image: all attend to them, they attend to all
  anchors: score                # score (highest scores0/1, else the first = strongest keypoints) | spread (farthest points)
  k_cross: 10                   # most similar keypoints of the other image (cosine), union of both directions
  cross_graph: per_layer        # per_layer (current embeddings before every cross block) | every:R (every R blocks) | once (input descriptors, before the first layer); kept on the remaining points after pruning
  depth: null                   # keep only the first N layers of the weights (null: all n_layers)
  edge_features: true           # the five epipolar / time features on cross edges (zero-initialised projections)
  use_time: true                # false zeroes the time difference (no t0 / t1 needed)
  filter_threshold: 0.1         # minimum assignment probability of a match
  depth_confidence: 0.95        # inference early stopping (LightGlue's rule); -1 disables
  width_confidence: 0.99        # inference point pruning (LightGlue's rule); -1 disables
  confidence_loss_weight: 1.0   # the confidence tokens' BCE, so that early exit follows the new layers
  moving_loss_weight: 1.0       # weight of keypoints on moving objects in the unmatchable NLL terms
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4
scheduler: null
freeze: null                    # fnmatch patterns of matcher parameters left untrained, e.g. ["layers.*", "input_projection.*"]
scheduler_interval: epoch
