"""Files the library writes and reads: atomic output, photos, video, depth maps, safe unpickling."""
