"""Robot models (URDF) shipped with hilctl; found by name through hilctl.model.urdf_path."""
