"""gmsh box meshes refined in a band around the initial membrane."""
