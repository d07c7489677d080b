"""Episodes to model inputs: graphs from meshes or clouds, smoothed forces, and the stages that
run them."""
