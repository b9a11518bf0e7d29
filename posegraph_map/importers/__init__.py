"""Readers for scan layouts other than the session format (see ``posegraph_map.session``)."""
