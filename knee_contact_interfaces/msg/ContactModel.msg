# What a contact node serves, for a client to build the same backend in its own process
# (published latched, transient local, like robot_description).

# Backend: ef, kriging or polyfourier
string backend
# JSON: {"config": the contact node's effective configuration (SI, config/default.yaml keys),
#        "binding": what determines the model, mesh files by their bytes, and its hashes}
string config_json
# SHA-256 (hex) of the binding: geometry (mesh bytes included), contact and,
# for a surrogate, the surrogate's design
string config_hash
# The model's files: a surrogate's model.json and the files it lists; the EF model's user meshes
ModelFile[] files
# SHA-256 (hex) over backend, config_json, config_hash and every file's name and bytes
string sha256
