//! tjy_cloud: the point-cloud core shared by the nodes.
