"""Pure geometry functions (cameras, frames, barycentrics, closest points, winding numbers)."""
