"""Physics refinement of the pose stream (numpy + scipy.sparse + OSQP): see optimizer.py."""
