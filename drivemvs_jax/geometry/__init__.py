"""Camera geometry shared by the model, the data pipeline and evaluation (DESIGN.md §2).

Modules: `cameras` (poses and intrinsics), `warp` (back-projection, projection, sampling),
`depth_bins` (depth planes and depth/logit transforms), `normals` (normals from depth),
`lidar` (point clouds to sparse prompts, beam selection, synthesis from dense depth).
"""
