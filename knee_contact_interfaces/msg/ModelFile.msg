# One file of a contact model, as bytes, with its SHA-256 (hex).
string name
uint8[] data
string sha256
