"""The paper's metrics and drawing boxes on images."""
