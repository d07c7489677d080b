"""The versioned store: file hashes, manifests and their verification, lineage, diff, remotes."""
