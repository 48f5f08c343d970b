# What a contact node serves, for a client to build the same backend in its own process
# (published latched, transient local, like robot_description).

# Backend: ef, kriging or polyfourier
string backend
# Effective configuration of the contact node, as JSON (SI units, config/default.yaml keys)
string config_json
# SHA-256 (hex) of what determines the model: geometry (mesh bytes included), contact and,
# for a surrogate, the surrogate's design
string config_hash
# The model's files: a surrogate's model.json and <family>.npz; the EF model's user meshes
ModelFile[] files
# SHA-256 (hex) over backend, config_json, config_hash and every file's name and bytes
string sha256
