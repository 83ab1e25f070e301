"""tomgs_recon.evaluation"""
