"""Generated USD plugin files (plugInfo.json, generatedSchema.usda); see scripts/generate_schema.py."""
