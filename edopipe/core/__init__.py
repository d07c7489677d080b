"""The rig's vocabulary: typed records, the rig's frames and transforms, the closed sets."""
